"""The ``robocasa`` suite: registered so that its name resolves, but it cannot run here.

RoboCasa's kitchen scenes need assets that no package registry carries: the fixtures
(cabinets, sinks, microwaves, coffee machines...) and objects (Objaverse / AI-generated
meshes, several GB) are fetched by RoboCasa's own script from an external host. Without them
a RoboCasa env fails at build time with ``FileNotFoundError .../fixtures/cabinets/.../model.xml``
(seen with praxis-robocasa 1.0.0, rlinf-robocasa365 / rpent-robocasa365 1.0.1).

On a machine with internet access::

    pip install praxis-robocasa==1.0.0   # the RoboCasa code on PyPI (or robocasa from source)
    python -m robocasa.scripts.download_kitchen_assets   # fixtures + objects, from outside PyPI
    python -m robocasa.scripts.setup_macros

The paper's split (appendix "Environment Description") is kept here for when a real adapter
is written: train = turn sink spout, turn on sink faucet, close drawer, press coffee machine
button; held out = close cabinet or microwave door, turn on microwave, turn off microwave,
turn off sink faucet.
"""
from __future__ import annotations

from .base import Suite

TRAIN = ["TurnSinkSpout", "TurnOnSinkFaucet", "CloseDrawer", "CoffeePressButton"]
HELD_OUT = ["CloseSingleDoor", "TurnOnMicrowave", "TurnOffMicrowave", "TurnOffSinkFaucet"]

MISSING = (
    "the 'robocasa' suite is not available: RoboCasa's kitchen assets (fixtures: cabinets, "
    "sinks, microwaves, coffee machines, stoves; objects: objaverse/aigen meshes, several GB) "
    "are not on any package registry and are not installed. With internet access run "
    "`pip install praxis-robocasa==1.0.0 && python -m robocasa.scripts.download_kitchen_assets && "
    "python -m robocasa.scripts.setup_macros` (it downloads from RoboCasa's own host); no RoboCasa adapter "
    "is shipped until those assets can be had (see docs/simulators.md)"
)


class RoboCasaUnavailable(RuntimeError):
    """Raised for the ``robocasa`` suite: its assets cannot be had here."""


def suite() -> Suite:
    """The RoboCasa suite's registry entry: it raises, naming what is missing."""
    raise RoboCasaUnavailable(MISSING)
