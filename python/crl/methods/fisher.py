"""The diagonal empirical Fisher, Σ_n (∂ log π(a_n | s_n) / ∂θ)², for many samples at once.

One backward pass per sample is exact and slow (EWC's estimate takes up to 65,536 of them).
For a linear layer y = x Wᵀ + b, the gradient of sample n's log-probability is
Σ_t g_{n,t} a_{n,t}ᵀ (g: the gradient at the layer's output, a: its input, t: the positions
the layer is applied at), so one backward pass over a chunk of samples gives every sample's
gradient from what the layer saw and received: the squares are taken per sample, then
summed. LoRA's adapters (PEFT's ``lora_A``/``lora_B``) are linear layers; when a trainable
parameter belongs to anything else, :func:`squared_grads` says so and the caller takes the
one-sample path.

Exact only if samples do not interact in the forward pass (no batch statistics): the VLA is
evaluated in eval mode and normalises per sample.
"""
from __future__ import annotations

from typing import Callable

import torch
from torch import nn


def linear_owners(model: nn.Module, params: dict[str, torch.Tensor]) -> dict[str, tuple[nn.Linear, str]] | None:
    """Each trainable parameter's linear layer and role (``weight``/``bias``), or None if a
    trainable parameter belongs to another kind of module."""
    owners: dict[str, tuple[nn.Linear, str]] = {}
    for mname, m in model.named_modules():
        for pname, p in m.named_parameters(recurse=False):
            full = f"{mname}.{pname}" if mname else pname
            if full in params:
                if not isinstance(m, nn.Linear):
                    return None
                owners[full] = (m, pname)
    return owners if len(owners) == len(params) else None


def squared_grads(model: nn.Module, params: dict[str, torch.Tensor], n: int,
                  log_prob_sum: Callable[[slice], torch.Tensor], chunk: int = 256) -> dict[str, torch.Tensor] | None:
    """Σ over samples 0..n−1 of each parameter's squared per-sample gradient, where
    ``log_prob_sum(rows)`` is the summed log-probability of samples ``rows``.

    None (the caller takes the one-sample path) when a trainable parameter is not a linear
    layer's, or when the layers' record fails either check on the first chunk: the
    per-sample gradients must add up to the chunk's gradient (a layer whose weight is used
    without calling it leaves a gap), and the first sample's must equal its own backward
    pass (a layer that puts the batch on another axis mixes samples)."""
    owners = linear_owners(model, params)
    if owners is None:
        return None
    layers = {id(m): m for m, _ in owners.values()}
    seen: dict[int, list[tuple[torch.Tensor, torch.Tensor]]] = {k: [] for k in layers}

    def forward_hook(m, inputs, out):
        a = inputs[0].detach()
        out.register_hook(lambda g, m=m, a=a: seen[id(m)].append((a, g.detach())))

    def per_sample(rows: slice) -> tuple[dict[str, torch.Tensor], tuple]:
        """Each parameter's gradient per sample of ``rows`` [b, *shape], and autograd's sum."""
        b = rows.stop - rows.start
        for calls in seen.values():
            calls.clear()
        grads = torch.autograd.grad(log_prob_sum(rows), list(params.values()), allow_unused=True)
        out = {}
        for key, (m, role) in owners.items():
            grad = torch.zeros((b, *params[key].shape), dtype=params[key].dtype)
            for a, g in seen[id(m)]:  # every application of the layer adds to a sample's gradient
                a, g = a.reshape(b, -1, a.shape[-1]), g.reshape(b, -1, g.shape[-1])
                grad += torch.einsum("nto,nti->noi", g, a) if role == "weight" else g.sum(1)
            out[key] = grad
        return out, grads

    def close(x: torch.Tensor, y: torch.Tensor | None) -> bool:
        y = torch.zeros_like(x) if y is None else y
        return bool(torch.allclose(x, y, rtol=1e-4, atol=1e-6 * max(1.0, float(y.abs().max()))))

    handles = [m.register_forward_hook(forward_hook) for m in layers.values()]
    total = {k: torch.zeros_like(p) for k, p in params.items()}
    try:
        for start in range(0, n, chunk):
            grads, summed = per_sample(slice(start, min(n, start + chunk)))
            if start == 0:
                _, alone = per_sample(slice(0, 1))
                if not all(close(grads[k].sum(0), g) and close(grads[k][0], a)
                           for k, g, a in zip(params, summed, alone)):
                    return None
            for k, g in grads.items():
                total[k] += (g ** 2).sum(0)
    finally:
        for h in handles:
            h.remove()
    return total
