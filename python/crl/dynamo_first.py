"""Imports ``torch._dynamo`` (and with it Triton) before any simulator exists.

Triton, which AdamW imports through ``torch._dynamo`` on its first step, segfaults when it is
first imported after MuJoCo has set up its GL context. A module that builds optimizers (the
trainer, the base's builder) imports this one before anything that can build a simulator; a
process that only acts (an actor) does not, and starts 3 s sooner.
"""
try:
    import torch._dynamo  # noqa: F401
except Exception:  # pragma: no cover
    pass
