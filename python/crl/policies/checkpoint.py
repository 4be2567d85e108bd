"""The base checkpoint's identity: its pretraining recipe, its network options and its path.

A base VLA is built once per (recipe, suite, config fields it depends on, network options) and
cached under ``.cache/base/``; :func:`base_path` names the file with a short hash of all of
them (:func:`base_key` plus the options), so that a changed recipe or a changed task list
never reuses a stale base. The suite's task lists are part of that identity, which is why this
module, alone among the policy modules, looks up the suite (:func:`crl.envs.get_suite`).

The recipe itself runs in :mod:`crl.pretrain`.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from ..envs import get_suite

REPO_ROOT = Path(__file__).resolve().parents[3]

# The base's recipe. Any change here (or in the config fields of :func:`base_key`) changes the
# checkpoint's file name (a short hash, see :func:`base_path`): a stale base is never reused.
DEFAULTS = {"demos_per_task": 20, "steps": 1000, "seed": 0, "batch_size": 64, "lr": 2e-3,
            "noise": 0.1, "target": 0.5, "eval_every": 500, "eval_states": 8}
# Per-suite changes to DEFAULTS. Tabletop's place tasks share one scene, so the base must learn
# to read the instruction: that takes more demos and steps. Its target 0.9 is not reached: it
# trains all the steps and keeps the best of the evaluations (the summary next to the
# checkpoint, ``.pt.json``, records the success it reached).
SUITE_RECIPES = {"tabletop": {"demos_per_task": 40, "steps": 6000, "eval_every": 2000, "target": 0.9}}
# Part of base_key: raised whenever the network or its training data change in a way that the
# other fields of the key do not show.
RECIPE_VERSION = 3

# The options of the default network (crl.policies.vla_net.VLANet), ``policy.options`` in a
# config; they are part of the checkpoint's name.
DEFAULT_OPTIONS = {"width": 160, "depth": 4, "heads": 4, "trunk": "transformer", "film": True}
TRUNKS = ("transformer", "mlp")

# The action heads (``policy.head``, see :mod:`crl.policies.vla_net`) and what ``policy.chunk =
# 0`` means for each: H, the env steps one decision covers. "parallel" (the default) and "ar"
# decode one action of 7 tokens; "chunked" (OpenVLA-OFT) 8 actions of 7 tokens; "flow" (π0)
# one continuous action (a flow base of chunk 4 learns less than one of chunk 1 on the fixture
# suite: docs/measurements.md).
HEADS = ("parallel", "ar", "chunked", "flow")
DEFAULT_CHUNK = {"parallel": 1, "ar": 1, "chunked": 8, "flow": 1}
# ``policy.flow``: S Euler steps of the denoising chain and the Flow-SDE noise level (RLinf's
# π0 defaults, examples/embodiment/config/model/pi0.yaml: num_steps 4, noise_level 0.5).
DEFAULT_FLOW = {"steps": 4, "noise_level": 0.5}


def recipe(suite: str, config: dict | None = None) -> dict:
    """The pretraining arguments for ``suite``: DEFAULTS with the suite's changes, and the
    config's ``policy.pretrain_steps`` when set (a study's miniature builds its bases quickly)."""
    r = {**DEFAULTS, **SUITE_RECIPES.get(suite, {})}
    steps = int(((config or {}).get("policy") or {}).get("pretrain_steps") or 0)
    if steps:
        r.update(steps=steps, eval_every=min(r["eval_every"], steps))
    return r


def pretrain_tasks(config: dict, suite) -> tuple[list[str], list[str]]:
    """(tasks to behaviour-clone, held-out tasks): every training task of the suite plus the
    config's, minus the config's held-out tasks (so a quickstart with 3 training tasks still
    gets a base that saw all of the suite's training skills/colours/targets)."""
    held = list(config["suite"].get("held_out") or suite.held_out)
    train = list(dict.fromkeys(list(suite.train) + list(config["suite"].get("train") or [])))
    train = [t for t in train if t not in held and t != "flaky"]  # flaky: the fixture's fault task
    return train, held


def base_key(config: dict) -> dict:
    """Everything the base checkpoint depends on (hashed into its default file name)."""
    s = config["suite"]
    train, _ = pretrain_tasks(config, get_suite(s["name"]))
    key = {"v": RECIPE_VERSION, "recipe": recipe(s["name"], config), "suite": s["name"],
           "image_size": int(s.get("image_size") or 64), "horizon": int(s.get("horizon") or 0),
           "train": sorted(train)}
    head = head_identity(head_options(config))
    if head:
        key["head"] = head   # parallel adds nothing: its bases keep their names
    path = demos_source(config)
    if path is not None:
        key["demos"] = demos_fingerprint(path)  # a base cloned from files, not the expert
    return key


def demos_source(config: dict) -> Path | None:
    """``suite.demos`` as a path (demonstrations from files, :mod:`crl.demos`), or None when
    the suite's scripted expert is to be used; an error that names the key when the path does
    not exist."""
    p = str(config.get("suite", {}).get("demos") or "")
    if not p:
        return None
    path = Path(p).expanduser()
    if not path.exists():
        raise FileNotFoundError(f"suite.demos = {p!r}: no such file or directory (a LeRobotDataset v3.0 directory, "
                                "or LIBERO .hdf5 demonstration files; `coordinator export RUN --lerobot DIR` writes the former)")
    return path


def demos_fingerprint(path: Path) -> str:
    """A short hash of the demonstration files' names and sizes (and LeRobot's info.json): the
    base checkpoint built from them is cached under a name that changes when they do."""
    path = Path(path)
    files = sorted(p for p in ([path] if path.is_file() else path.rglob("*")) if p.is_file())
    h = hashlib.sha256()
    for p in files:
        h.update(f"{p.relative_to(path) if p != path else p.name}:{p.stat().st_size}\n".encode())
        if p.name == "info.json":
            h.update(p.read_bytes())
    return h.hexdigest()[:12]


def check_options(options: dict | None) -> dict:
    """``policy.options`` validated against DEFAULT_OPTIONS (a clear error for a typo)."""
    options = dict(options or {})
    unknown = sorted(set(options) - set(DEFAULT_OPTIONS))
    if unknown:
        raise ValueError(f"policy.options: unknown key(s) {', '.join(unknown)} for crl.policies.vla "
                         f"(known: {', '.join(DEFAULT_OPTIONS)})")
    for k, v in options.items():
        if k == "film":
            if not isinstance(v, bool):
                raise ValueError(f"policy.options.film = {v!r}: expected true or false")
            continue
        if k == "trunk":
            if v not in TRUNKS:
                raise ValueError(f"policy.options.trunk = {v!r}: expected one of {', '.join(TRUNKS)}")
            continue
        if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
            raise ValueError(f"policy.options.{k} = {v!r}: expected a positive integer")
    return options


def resolve_head(head: str, chunk: int) -> tuple[str, int]:
    """(``policy.head``, H) checked, ``chunk`` 0 resolved to the head's default: the rule a
    config (:func:`head_options`) and a network built directly (``VLANet``) both follow."""
    if head not in HEADS:
        raise ValueError(f"policy.head = {head!r}: expected one of {', '.join(HEADS)}")
    if not isinstance(chunk, int) or isinstance(chunk, bool) or chunk < 0:
        raise ValueError(f"policy.chunk = {chunk!r}: expected a non-negative integer (0: the head's default)")
    chunk = chunk or DEFAULT_CHUNK[head]
    if head in ("parallel", "ar") and chunk != 1:
        raise ValueError(f"policy.chunk = {chunk}: the {head} head decodes one action per decision "
                         "(chunk 0 or 1; policy.head = \"chunked\" or \"flow\" predict chunks)")
    return head, chunk


def head_options(config: dict) -> dict:
    """``policy.head``, ``policy.chunk`` and ``policy.flow`` resolved with their defaults and
    validated: {"head", "chunk" (H, never 0), "steps" (S), "noise_level"}."""
    pol = config.get("policy", {})
    head, chunk = resolve_head(pol.get("head") or "parallel", pol.get("chunk") or 0)
    flow = dict(pol.get("flow") or {})
    unknown = sorted(set(flow) - set(DEFAULT_FLOW))
    if unknown:
        raise ValueError(f"policy.flow: unknown key(s) {', '.join(unknown)} (known: {', '.join(DEFAULT_FLOW)})")
    steps = flow.get("steps") or DEFAULT_FLOW["steps"]
    noise = DEFAULT_FLOW["noise_level"] if flow.get("noise_level") is None else flow["noise_level"]
    if not isinstance(steps, int) or isinstance(steps, bool) or steps <= 0:
        raise ValueError(f"policy.flow.steps = {steps!r}: expected a positive integer")
    if isinstance(noise, bool) or not isinstance(noise, (int, float)) or not noise >= 0:
        raise ValueError(f"policy.flow.noise_level = {noise!r}: expected a non-negative number")
    return {"head": head, "chunk": int(chunk), "steps": int(steps), "noise_level": float(noise)}


def head_identity(head: dict | None) -> dict:
    """What of :func:`head_options` the base depends on: nothing for the parallel head (its
    bases keep their names), else head and chunk, and for flow the steps its evaluation ran
    (the noise level only changes the sampling GRPO does, never the base)."""
    if not head or head["head"] == "parallel":
        return {}
    out = {"head": head["head"], "chunk": head["chunk"]}
    if head["head"] == "flow":
        out["steps"] = head["steps"]
    return out


def default_base_path(suite: str, options: dict | None = None, head: dict | None = None) -> Path:
    """``.cache/base/{suite}-vla.pt`` under the repo root (non-default options and a head other
    than parallel, as :func:`head_options` resolves it, get a suffix)."""
    opts = {**DEFAULT_OPTIONS, **(options or {})}
    suffix = "" if opts == DEFAULT_OPTIONS else f"-w{opts['width']}d{opts['depth']}h{opts['heads']}"
    if opts["trunk"] != "transformer":
        suffix += f"-{opts['trunk']}"
    if not opts["film"]:
        suffix += "-nofilm"
    ident = head_identity(head)
    if ident:
        suffix += {"ar": "-ar", "chunked": f"-chunked{ident['chunk']}",
                   "flow": f"-flow{ident['chunk']}s{ident.get('steps')}"}[ident["head"]]
    return REPO_ROOT / ".cache" / "base" / f"{suite}-vla{suffix}.pt"


# Bases that come with the checkout (``assets/base/``), built by :mod:`crl.pretrain` with the
# recipe their file name's hash names: a fresh clone copies one into ``.cache/base/`` instead
# of spending a quarter of an hour building it. A changed recipe or config changes the name,
# so a shipped base is never used for what it was not built for.
SHIPPED_DIR = REPO_ROOT / "assets" / "base"


def building_bases() -> bool:
    """``CRL_BUILD_BASE=1``: bases are built by their recipe, never copied from the checkout."""
    return os.environ.get("CRL_BUILD_BASE") == "1"


def shipped_base(path: Path) -> Path | None:
    """The shipped base with ``path``'s file name, if the checkout has one."""
    p = SHIPPED_DIR / Path(path).name
    return p if p.exists() else None


def base_path(config: dict) -> Path:
    """``policy.base``, else ``.cache/base/{suite}-vla[-opts][-head]-{hash}.pt`` where the hash
    covers the pretraining recipe and the config fields the base depends on (image size,
    horizon, task lists, a head other than parallel; see :func:`base_key`), so a changed recipe
    never reuses a stale base. ``policy.pretrain_steps`` shortens only a base that must be
    built: where the checkout ships the full recipe's base, that one is used (a study's
    miniature of a row on the quickstart's network trains from the real base; under
    ``CRL_BUILD_BASE=1``, which builds bases rather than copy them, it is not)."""
    base = config["policy"].get("base") or ""
    if base:
        p = Path(base)
        return p if p.is_absolute() else REPO_ROOT / p
    if int(config["policy"].get("pretrain_steps") or 0) and not building_bases():
        full = recipe_base_path({**config, "policy": {**config["policy"], "pretrain_steps": 0}})
        if shipped_base(full):
            return full
    return recipe_base_path(config)


def recipe_base_path(config: dict) -> Path:
    """The cache path of the base that ``config``'s recipe builds (see :func:`base_path`)."""
    opts = {**DEFAULT_OPTIONS, **check_options(config["policy"].get("options"))}
    if opts["trunk"] == "transformer":
        del opts["trunk"]   # only a non-default trunk is part of the key (as in the file name's suffix)
    key = json.dumps({**base_key(config), "options": opts}, sort_keys=True)
    tag = hashlib.sha256(key.encode()).hexdigest()[:8]
    p = default_base_path(config["suite"]["name"], config["policy"].get("options"), head_options(config))
    return p.with_name(f"{p.stem}-{tag}{p.suffix}")


def save_base(net: torch.nn.Module, path, meta: dict | None = None) -> None:
    """Writes a base network (its ``arch``, weights and ``meta``) to ``path`` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + f".tmp{os.getpid()}")
    import torch   # here: finding a base's name and path needs no torch, and `learner pretrain` starts fast

    torch.save({"arch": net.arch, "state_dict": net.state_dict(), "meta": meta or {}}, tmp)
    os.replace(tmp, path)
