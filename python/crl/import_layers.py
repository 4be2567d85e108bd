"""Which crl module sits in which layer: a module imports only modules of its own layer or of
a lower one, and no import cycle exists (``python/tests/test_imports.py`` checks both, over
every import in every file, function-local ones included).

Low to high: what everything builds on, the simulators, the policies (the protocol, the base
checkpoint's identity, the networks), the rollouts that join them, the GRPO loss, the
continual-learning methods, the trainer, the base's builder, and the entry points that
nothing in crl imports. A new module gets a row here.
"""
from __future__ import annotations

IMPORT_LAYERS: list[tuple[str, list[str]]] = [
    ("leaves", ["crl", "crl.config", "crl.dynamo_first", "crl.import_layers", "crl.success_matrix", "crl.topics"]),
    ("simulators", ["crl.envs", "crl.envs.base", "crl.envs.fixture", "crl.envs.tabletop",
                    "crl.envs.tabletop.geometry", "crl.envs.tabletop.scene", "crl.envs.tabletop.layouts",
                    "crl.envs.tabletop.env",
                    "crl.envs.libero_suite", "crl.envs.maniskill_suite", "crl.envs.robocasa_suite",
                    "crl.envs.robosuite_suite"]),
    ("policy protocol", ["crl.policies.base"]),
    # the base's identity depends on the suite's task lists: the one edge from policies to envs
    ("base checkpoint", ["crl.policies.checkpoint"]),
    ("policies", ["crl.policies", "crl.policies.vla_net", "crl.policies.lora", "crl.policies.vla", "crl.policies.hf", "crl.policies.pi0"]),
    # demonstrations from files (LeRobotDataset, LIBERO HDF5), what the rollouts' demos take
    # instead of a scripted expert; the base's identity names their fingerprint
    ("demonstrations", ["crl.lerobot", "crl.demos"]),
    ("rollouts", ["crl.rollout"]),
    ("GRPO loss", ["crl.grpo"]),
    ("methods", ["crl.methods", "crl.methods.base", "crl.methods.dwe", "crl.methods.ewc",
                 "crl.methods.fisher", "crl.methods.replay", "crl.methods.retain", "crl.methods.sft",
                 "crl.methods.slca"]),
    ("trainer", ["crl.trainer"]),
    ("base builder", ["crl.pretrain"]),
    ("entry points", ["crl.rl_loop", "crl.analysis", "crl.bench", "crl.engine", "crl.plots", "crl.client",
                      "crl.loggers", "crl.videos"]),
]

# Edges that the layers allow but the design does not: (importing package, imported package,
# importers exempt, why).
FORBIDDEN_EDGES: list[tuple[str, str, tuple[str, ...], str]] = [
    ("crl.policies", "crl.envs", ("crl.policies.checkpoint",),
     "a policy module reaches no simulator; only the base checkpoint's identity reads a suite"),
]


def layer_of() -> dict[str, int]:
    """{module: its layer's index} (0 the lowest) from :data:`IMPORT_LAYERS`."""
    return {m: i for i, (_, modules) in enumerate(IMPORT_LAYERS) for m in modules}
