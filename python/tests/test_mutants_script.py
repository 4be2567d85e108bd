"""`make mutants`'s bookkeeping (scripts/mutants.py): which file a mutmut mutant is in, and
what counts as killed — the score it writes into docs/testing.md is only as good as these."""
from __future__ import annotations

import importlib.util
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "mutants.py"
spec = importlib.util.spec_from_file_location("crl_mutants_script", SCRIPT)
mutants = importlib.util.module_from_spec(spec)
spec.loader.exec_module(mutants)


def test_a_mutant_belongs_to_its_own_file_and_a_package_init_to_no_submodule():
    in_file = mutants.in_file
    assert in_file("crl.methods.ewc.x_penalty__mutmut_3", "crl/methods/ewc.py")
    assert in_file("crl.methods.ewc.xǁEWCǁpenalty__mutmut_1", "crl/methods/ewc.py")
    assert not in_file("crl.methods.ewc.x_penalty__mutmut_3", "crl/methods/fisher.py")
    assert not in_file("crl.methods.ewcx.x_penalty__mutmut_3", "crl/methods/ewc.py")
    # A package's __init__.py is the package's module: its own functions, not its submodules'.
    assert in_file("crl.methods.x_make__mutmut_1", "crl/methods/__init__.py")
    assert not in_file("crl.methods.ewc.x_penalty__mutmut_3", "crl/methods/__init__.py")
    # A folder holds everything under it.
    assert in_file("crl.methods.ewc.x_penalty__mutmut_3", "crl/methods/")
    assert not in_file("crl.grpo.x_loss__mutmut_1", "crl/methods/")


def test_a_mutant_no_test_reaches_survives_and_one_that_does_not_build_counts_for_nothing():
    rows = [{"status": s} for s in ("killed", "killed", "timeout", "survived", "no tests", "unviable")]
    assert mutants.score(rows) == (5, 3, 2, 3 / 5)
    assert mutants.score([{"status": "unviable"}]) == (0, 0, 0, None)
