"""A broken learner for tests/test_grpo_learns.py: on a PYTHONPATH, this makes every
process that later imports ``crl.trainer`` negate the group advantages of each update batch
(the Rust learner computes them; the loss receives them flipped), as if groups.rs had the
sign of Â wrong. The learning test must fail against this learner.

Python imports ``sitecustomize`` when it starts, before the venv's packages are on the path,
so the patch is applied when ``crl.trainer`` is first imported, not here.
"""
import importlib.abc
import importlib.machinery
import sys


class _FlipOnImport(importlib.abc.MetaPathFinder):
    """Finds ``crl.trainer`` as usual and wraps ``Trainer.update`` once it has loaded."""

    def find_spec(self, name, path, target=None):
        if name != "crl.trainer":
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        load = spec.loader.exec_module

        def exec_module(module):
            load(module)
            update = module.Trainer.update

            def flipped(self, batch):
                import numpy as np

                batch = dict(batch, advantages=-np.asarray(batch["advantages"], np.float32))
                return update(self, batch)

            module.Trainer.update = flipped
            print("[mutant] crl.trainer.Trainer.update negates the advantages", file=sys.stderr, flush=True)

        spec.loader.exec_module = exec_module
        return spec


sys.meta_path.insert(0, _FlipOnImport())
