"""Simulator suites, looked up by name.

``get_suite("tabletop")`` returns a :class:`~crl.envs.base.Suite`; ``make(suite, task, **opts)``
builds one environment. Suites register lazily so that importing crl does not import every
simulator (robosuite, LIBERO and ManiSkill live in venvs of their own).
"""
from __future__ import annotations

import importlib

from .base import ACTION_DIM, Env, Suite, TaskSpec

# suite name -> "module:function" returning a Suite
_REGISTRY: dict[str, str] = {
    "fixture": "crl.envs.fixture:suite",
    "tabletop": "crl.envs.tabletop:suite",
    "robosuite": "crl.envs.robosuite_suite:suite",            # .venv-robosuite (make setup-robosuite)
    "libero_spatial": "crl.envs.libero_suite:libero_spatial",  # .venv-libero (make setup-libero)
    "libero_object": "crl.envs.libero_suite:libero_object",
    "libero_10": "crl.envs.libero_suite:libero_10",
    "libero_30": "crl.envs.libero_suite:libero_30",           # spatial + object + 10 in sequence
    "maniskill": "crl.envs.maniskill_suite:suite",            # .venv-maniskill (make setup-maniskill)
    "robocasa": "crl.envs.robocasa_suite:suite",              # raises: assets not obtainable offline
}
_CACHE: dict[str, Suite] = {}


def register(name: str, entry: str) -> None:
    """Adds a suite: ``entry`` is ``"module:function"`` returning a Suite."""
    _REGISTRY[name] = entry


def suite_names() -> list[str]:
    """The registered suites' names, sorted."""
    return sorted(_REGISTRY)


def get_suite(name: str) -> Suite:
    """A registered suite by name, or your own by entry point: ``suite.name =
    "package.module:function"`` (a function returning a :class:`Suite`)."""
    if ":" in name and name not in _REGISTRY:
        module, func = name.split(":", 1)
        try:
            factory = getattr(importlib.import_module(module), func)
        except (ImportError, AttributeError) as e:
            raise KeyError(f"suite entry point {name!r} does not load: {e}") from e
        if name not in _CACHE:
            s = factory()
            if not isinstance(s, Suite):
                raise TypeError(f"suite entry point {name!r} returned {type(s).__name__}, not crl.envs.Suite")
            _CACHE[name] = s
        return _CACHE[name]
    if name not in _REGISTRY:
        raise KeyError(f"unknown suite {name!r}; registered suites: {', '.join(suite_names())}")
    if name not in _CACHE:
        module, func = _REGISTRY[name].split(":")
        _CACHE[name] = getattr(importlib.import_module(module), func)()
    return _CACHE[name]


def make(suite: str, task: str, **opts) -> Env:
    """One environment of ``task`` in ``suite`` (``opts``: image_size, horizon, perturbation, ...)."""
    s = get_suite(suite)
    s.task(task)  # a clear error for an unknown task
    return s.make(task, **opts)


__all__ = ["ACTION_DIM", "Env", "Suite", "TaskSpec", "register", "suite_names", "get_suite", "make"]
