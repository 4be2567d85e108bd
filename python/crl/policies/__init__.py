"""Policies: ``load_policy(config)`` resolves ``config["policy"]["entry"]`` ("module:factory").

The factory is called with the **whole** resolved run config (it needs ``suite.name`` for the
default base checkpoint and ``grpo.temperature`` for its sampling distribution), and returns an
object with the :class:`~crl.policies.base.Policy` protocol. A factory that takes an
``acting_only`` keyword is told when the policy will only act and load adapters (an actor's),
so that it can skip what only training needs (crl's VLA skips importing PEFT).
"""
from __future__ import annotations

import importlib
import inspect

from .base import ACTION_DIM, N_BINS, Policy, actions_to_tokens, tokens_to_actions


def resolve_entry(entry: str):
    """The callable named by ``"package.module:function"``; errors name the entry."""
    if not isinstance(entry, str) or entry.count(":") != 1:
        raise ValueError(f"policy.entry = {entry!r}: expected 'package.module:factory', "
                         "e.g. 'crl.policies.vla:make'")
    module_name, attr = entry.split(":")
    try:
        module = importlib.import_module(module_name)
    except Exception as e:  # ImportError, or an error raised while importing it
        raise ImportError(f"policy.entry = {entry!r}: cannot import module {module_name!r}: "
                          f"{type(e).__name__}: {e}") from e
    try:
        factory = getattr(module, attr)
    except AttributeError as e:
        raise ImportError(f"policy.entry = {entry!r}: module {module_name!r} has no attribute "
                          f"{attr!r}") from e
    if not callable(factory):
        raise TypeError(f"policy.entry = {entry!r}: {attr!r} is not callable")
    return factory


def load_policy(config: dict, acting_only: bool = False) -> Policy:
    """Builds the policy the run config names: ``factory(config)``, with ``acting_only`` for a
    factory that takes it."""
    entry = config.get("policy", {}).get("entry") or "crl.policies.vla:make"
    factory = resolve_entry(entry)
    if acting_only and "acting_only" in inspect.signature(factory).parameters:
        return factory(config, acting_only=True)
    return factory(config)


__all__ = ["ACTION_DIM", "N_BINS", "Policy", "actions_to_tokens", "tokens_to_actions",
           "load_policy", "resolve_entry"]
