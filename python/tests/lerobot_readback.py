"""Reads a LeRobotDataset with the ``lerobot`` package itself and prints what it sees as one
JSON object; run by ``test_lerobot.py`` in ``.venv-lerobot`` (lerobot cannot share the project
venv: requirements-lerobot.txt).

    .venv-lerobot/bin/python python/tests/lerobot_readback.py DATASET_DIR

Everything is lerobot's code: info.json, the Parquet files, the episode index, the tasks, and
the video frames, decoded by lerobot's default backend, torchcodec (FFmpeg's libraries from
apt), at the timestamps and within the tolerance lerobot checks.
"""
import json
import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import lerobot.datasets.lerobot_dataset as ld  # noqa: E402
import lerobot.datasets.video_utils as vu  # noqa: E402

backend = vu.get_safe_default_codec()
if backend != "torchcodec":
    sys.exit(f"lerobot would decode with {backend!r}, not its default torchcodec: install torchcodec in .venv-lerobot "
             "(requirements-lerobot.txt) and FFmpeg's libraries (scripts/setup.sh --tests)")
ds = ld.LeRobotDataset("local/crl", root=sys.argv[1], video_backend=backend)
items = []
for i in range(len(ds)):
    it = ds[i]
    items.append({k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in it.items()})
print(json.dumps({"len": len(ds), "episodes": ds.num_episodes, "fps": ds.fps, "backend": backend,
                  "tasks": ds.meta.tasks.index.tolist(), "items": items}))
