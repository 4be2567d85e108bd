"""crl's Python compute plane: simulators (``crl.envs``), policies (``crl.policies``), the GRPO
trainer (``crl.trainer``), and the bridge objects the Rust processes embed (``crl.engine``);
``crl.import_layers`` says which module may import which."""
