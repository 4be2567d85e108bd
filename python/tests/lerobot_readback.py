"""Reads a LeRobotDataset with the ``lerobot`` package itself and prints what it sees as one
JSON object; run by ``test_lerobot.py`` in ``.venv-lerobot`` (lerobot cannot share the project
venv: requirements-lerobot.txt).

    .venv-lerobot/bin/python python/tests/lerobot_readback.py DATASET_DIR

lerobot 0.4.4 decodes video through ``torchvision.io.VideoReader``, which the torchvision that
matches the project's torch (0.29) no longer has; where it is missing, lerobot's
``decode_video_frames`` is replaced by the same algorithm on PyAV (seek to the keyframe
before the first query, decode to the last, nearest frame per query, lerobot's own
``FrameTimestampError`` beyond ``tolerance_s``). Everything else — info.json, the Parquet
files, the episode index, the tasks, the timestamps' tolerance — is lerobot's code.
"""
import json
import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import av  # noqa: E402
import torch  # noqa: E402
import torchvision.io  # noqa: E402
import lerobot.datasets.lerobot_dataset as ld  # noqa: E402
import lerobot.datasets.video_utils as vu  # noqa: E402


def decode_video_frames_pyav(video_path, timestamps, tolerance_s, backend="pyav"):
    first, last = min(timestamps), max(timestamps)
    frames, ts = [], []
    with av.open(str(video_path)) as c:
        s = c.streams.video[0]
        c.seek(int(first / s.time_base), stream=s, backward=True, any_frame=False)
        for f in c.decode(s):
            t = float(f.pts * s.time_base)
            frames.append(torch.from_numpy(f.to_ndarray(format="rgb24")).permute(2, 0, 1))
            ts.append(t)
            if t >= last:
                break
    q = torch.tensor(timestamps, dtype=torch.float64)
    dist = (q[:, None] - torch.tensor(ts, dtype=torch.float64)[None, :]).abs()
    gap, nearest = dist.min(1)
    if not (gap < tolerance_s).all():
        raise vu.FrameTimestampError(f"query {q.tolist()} vs decoded {ts} beyond tolerance_s={tolerance_s} ({video_path})")
    return torch.stack([frames[i] for i in nearest]).float() / 255


if not hasattr(torchvision.io, "VideoReader"):
    vu.decode_video_frames = decode_video_frames_pyav
    ld.decode_video_frames = decode_video_frames_pyav  # lerobot_dataset imported it by name

ds = ld.LeRobotDataset("local/crl", root=sys.argv[1], video_backend="pyav")
items = []
for i in range(len(ds)):
    it = ds[i]
    items.append({k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in it.items()})
print(json.dumps({"len": len(ds), "episodes": ds.num_episodes, "fps": ds.fps,
                  "tasks": ds.meta.tasks.index.tolist(), "items": items}))
