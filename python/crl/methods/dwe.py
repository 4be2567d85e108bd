"""Dynamic weight expansion (parameter isolation): an isolated LoRA adapter per task, active
only for that task. Training task j never touches task i's adapter; task j is evaluated with
adapter j, held-out tasks (and tasks not trained yet) with the base model — the coordinator
routes evaluations by adapter slot, the slot being the task's name."""
from __future__ import annotations

import json
import os
import shutil

from .base import Method


class DWE(Method):
    """One LoRA adapter per task, selected by the task's name (parameter isolation)."""
    name = "dwe"

    def __init__(self, config: dict):
        super().__init__(config)
        self.active = "default"
        self.model = None          # the PEFT model whose per-task adapters this method manages
        self._restored: dict = {}  # per-task adapters read from a checkpoint, until restore()

    def begin_stage(self, trainer, stage: int, tasks: list[str]) -> None:
        """Adds the stage's task adapter (once) and makes it the trained and acting one."""
        model = self.model = trainer.policy.model
        task = tasks[0]
        if task not in model.peft_config:
            model.add_adapter(task, trainer.policy.peft_config)
        model.set_adapter(task)
        self.active = task

    def state_dict(self) -> dict:
        """Every task's adapter (a checkpoint must keep the earlier tasks' adapters too: they
        are what task i is evaluated with after the run resumes)."""
        from peft import get_peft_model_state_dict

        if self.model is None:   # no stage begun and no checkpoint restored: no task adapter yet
            return {"active": self.active, "adapters": {}}
        adapters = {name: {k: v.detach().cpu().clone() for k, v in
                           get_peft_model_state_dict(self.model, adapter_name=name).items()}
                    for name in self.model.peft_config if name != "default"}
        return {"active": self.active, "adapters": adapters}

    def load_state_dict(self, state: dict) -> None:
        """Keeps a checkpoint's adapters until :meth:`restore` can put them in the model."""
        self.active = state["active"]
        self._restored = dict(state["adapters"])

    def restore(self, trainer) -> None:
        """After a checkpoint load: re-create each task's adapter with its saved weights."""
        from peft import set_peft_model_state_dict

        model = self.model = trainer.policy.model
        for name, sd in self._restored.items():
            if name not in model.peft_config:
                model.add_adapter(name, trainer.policy.peft_config)
            set_peft_model_state_dict(model, sd, adapter_name=name)
        if self.active in model.peft_config:
            model.set_adapter(self.active)
        self._restored = {}

    def adapter_state(self, trainer) -> tuple[bytes, str]:
        """The active task's adapter, keyed as the actors' single adapter expects."""
        from peft import get_peft_model_state_dict
        from safetensors.torch import save

        model = trainer.policy.model
        sd = get_peft_model_state_dict(model, adapter_name=self.active)
        cfg = model.peft_config[self.active].to_dict()
        cfg = {k: (sorted(v) if isinstance(v, set) else v) for k, v in cfg.items()}
        return save({k: v.detach().cpu().contiguous() for k, v in sd.items()}), json.dumps(cfg, default=str)

    def save_adapter(self, trainer, out_dir: str) -> None:
        """``adapters/stage-k`` holds task k's adapter at the top level (PEFT puts a
        non-default adapter in a subdirectory named after it)."""
        trainer.policy.model.save_pretrained(out_dir, selected_adapters=[self.active])
        sub = os.path.join(out_dir, self.active)
        if os.path.isdir(sub):
            for f in os.listdir(sub):
                shutil.move(os.path.join(sub, f), os.path.join(out_dir, f))
            os.rmdir(sub)

    def adapter_meta(self, trainer) -> tuple[str, bytes]:
        """The active task's slot: actors keep one adapter per slot."""
        return self.active, b""
