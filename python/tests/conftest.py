"""Puts ``python/`` on sys.path so that ``import crl`` works from a clean checkout."""
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
import crl.dynamo_first  # noqa: E402,F401  (these tests build simulators, then optimizers, in one process)
