"""LeRobotDataset v3.0 both ways: a run's MCAP recordings out as a dataset that the ``lerobot``
package loads, and any such dataset's episodes in, as demonstrations (``suite.demos``).

    python -m crl.lerobot export --out DIR [--successful] RUN_DIR|RECORDINGS_DIR|FILE.mcap ...

(``coordinator export RUN --lerobot DIR`` runs it.) The layout is LeRobot's for codebase
v3.0, every episode in one data file and one MP4 per camera, back to back::

    meta/info.json    meta/stats.json    meta/tasks.parquet    meta/episodes/chunk-000/file-000.parquet
    data/chunk-000/file-000.parquet      videos/observation.images.{camera}/chunk-000/file-000.mp4

A frame is ``observation.state`` float32 [P] (crl's proprio), ``action`` float32 [7] (the
centre of each action token's bin: :func:`crl.policies.base.tokens_to_actions`, so that the
tokens come back exactly), ``next.reward`` float32, ``next.done`` and ``next.success`` bool,
and LeRobot's ``timestamp`` (s from the episode's start), ``frame_index``, ``episode_index``,
``index`` and ``task_index``; the task is the instruction, as LeRobot policies take it. Each
camera is H.264 (PyAV, 4:4:4 at quantiser 0: colours survive at 32², where 4:2:0 would
smear a small red plate into its background), ``fps`` = the recording's 20 Hz control rate.
Episode rows also carry ``crl/task``, ``crl/init_state``, ``crl/success``, ``crl/kind`` and
``crl/stage`` (which crl task an instruction belongs to, when two share one). Per-episode
statistics (LeRobot's ``stats/*`` columns) are not written; ``meta/stats.json`` has the
dataset's.
"""
from __future__ import annotations

import argparse
import base64
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .policies.base import tokens_to_actions

CODEBASE_VERSION = "v3.0"
FPS = 20
DATA_FILE = "data/chunk-000/file-000.parquet"
EPISODES_FILE = "meta/episodes/chunk-000/file-000.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"


@dataclass
class Episode:
    """One episode, in the columns both directions share."""

    instruction: str
    state: np.ndarray                   # float32 [T, P]
    action: np.ndarray                  # float32 [T, 7] in [-1, 1]
    cameras: dict[str, np.ndarray]      # name -> uint8 [T, H, W, 3]
    reward: np.ndarray | None = None    # float32 [T]
    success: bool = True
    meta: dict = field(default_factory=dict)  # crl/task, crl/init_state, ... (written as crl/{key})

    def __len__(self) -> int:
        return len(self.action)


# ---------------------------------------------------------------------------------------------
# writing

def write(out: Path, episodes: list[Episode], fps: int = FPS) -> dict:
    """Writes ``episodes`` as a LeRobotDataset v3.0 under ``out`` (which must not exist);
    returns its info.json."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} exists: export writes a new dataset directory (remove it, or pick another --out)")
    if not episodes:
        raise ValueError("no episodes to export (recordings hold episodes only with actors.record = true, "
                         "actors.videos_per_eval, or `actor rollout --record`)")
    first = episodes[0]
    cams = sorted(first.cameras)
    def shape(e: Episode):
        return sorted((k, v.shape[1:]) for k, v in e.cameras.items()), e.state.shape[1:]

    for e in episodes:
        if shape(e) != shape(first):
            raise ValueError(f"episodes differ in cameras, frame size or state size ({shape(e)} vs {shape(first)}, "
                             f"task {e.meta.get('task', e.instruction)!r}): export them into separate datasets")
    tasks = list(dict.fromkeys(e.instruction for e in episodes))
    task_index = {t: i for i, t in enumerate(tasks)}
    (out / "meta").mkdir(parents=True)

    cols: dict[str, list] = {k: [] for k in ("observation.state", "action", "next.reward", "next.done", "next.success",
                                             "timestamp", "frame_index", "episode_index", "index", "task_index")}
    starts = []
    n = 0
    for i, e in enumerate(episodes):
        T = len(e)
        starts.append(n)
        reward = np.zeros(T, np.float32) if e.reward is None else np.asarray(e.reward, np.float32)
        cols["observation.state"] += list(np.asarray(e.state, np.float32))
        cols["action"] += list(np.asarray(e.action, np.float32))
        cols["next.reward"] += list(reward)
        cols["next.done"] += [t == T - 1 for t in range(T)]
        cols["next.success"] += [bool(e.success) and t == T - 1 for t in range(T)]
        cols["timestamp"] += [t / fps for t in range(T)]
        cols["frame_index"] += list(range(T))
        cols["episode_index"] += [i] * T
        cols["index"] += list(range(n, n + T))
        cols["task_index"] += [task_index[e.instruction]] * T
        n += T
    P, A = first.state.shape[1], first.action.shape[1]
    vec = lambda rows, d: pa.array([r.tolist() for r in rows], pa.list_(pa.float32(), d))  # noqa: E731
    table = pa.table({
        "observation.state": vec(cols["observation.state"], P),
        "action": vec(cols["action"], A),
        "next.reward": pa.array(cols["next.reward"], pa.float32()),
        "next.done": pa.array(cols["next.done"], pa.bool_()),
        "next.success": pa.array(cols["next.success"], pa.bool_()),
        "timestamp": pa.array(cols["timestamp"], pa.float32()),
        **{k: pa.array(cols[k], pa.int64()) for k in ("frame_index", "episode_index", "index", "task_index")},
    })
    (out / DATA_FILE).parent.mkdir(parents=True)
    pq.write_table(table, out / DATA_FILE)

    shapes = {}
    for cam in cams:
        key = f"observation.images.{cam}"
        frames = np.concatenate([e.cameras[cam] for e in episodes])
        path = out / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0)
        _encode(path, frames, fps)
        shapes[key] = list(frames.shape[1:])

    ep_cols = {
        "episode_index": pa.array(range(len(episodes)), pa.int64()),
        "tasks": pa.array([[e.instruction] for e in episodes], pa.list_(pa.string())),
        "length": pa.array([len(e) for e in episodes], pa.int64()),
        "data/chunk_index": pa.array([0] * len(episodes), pa.int64()),
        "data/file_index": pa.array([0] * len(episodes), pa.int64()),
        "dataset_from_index": pa.array(starts, pa.int64()),
        "dataset_to_index": pa.array([s + len(e) for s, e in zip(starts, episodes)], pa.int64()),
    }
    for cam in cams:
        key = f"videos/observation.images.{cam}"
        ep_cols[f"{key}/chunk_index"] = pa.array([0] * len(episodes), pa.int64())
        ep_cols[f"{key}/file_index"] = pa.array([0] * len(episodes), pa.int64())
        ep_cols[f"{key}/from_timestamp"] = pa.array([s / fps for s in starts], pa.float64())
        ep_cols[f"{key}/to_timestamp"] = pa.array([(s + len(e)) / fps for s, e in zip(starts, episodes)], pa.float64())
    ep_cols["meta/episodes/chunk_index"] = pa.array([0] * len(episodes), pa.int64())
    ep_cols["meta/episodes/file_index"] = pa.array([0] * len(episodes), pa.int64())
    for k in sorted({k for e in episodes for k in e.meta}):
        ep_cols[f"crl/{k}"] = pa.array([e.meta.get(k) for e in episodes])
    ep_cols["crl/success"] = pa.array([bool(e.success) for e in episodes], pa.bool_())
    (out / EPISODES_FILE).parent.mkdir(parents=True)
    pq.write_table(pa.table(ep_cols), out / EPISODES_FILE)

    # LeRobot reads tasks.parquet as a pandas DataFrame indexed by the task string: the index
    # column and pandas' metadata that names it (without it, `item["task"]` is the number).
    tasks_table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                            "__index_level_0__": pa.array(tasks, pa.large_string())})
    pandas_meta = {"index_columns": ["__index_level_0__"], "column_indexes": [], "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
        {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": None}],
        "creator": {"library": "crl"}, "pandas_version": "2.0.0"}
    pq.write_table(tasks_table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()}), out / "meta" / "tasks.parquet")

    scalar = lambda dtype: {"dtype": dtype, "shape": [1], "names": None}  # noqa: E731
    features = {
        **{k: {"dtype": "video", "shape": s, "names": ["height", "width", "channels"],
               "info": {"video.height": s[0], "video.width": s[1], "video.codec": "h264", "video.pix_fmt": "yuv444p",
                        "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False}}
           for k, s in shapes.items()},
        "observation.state": {"dtype": "float32", "shape": [P], "names": None},
        "action": {"dtype": "float32", "shape": [A], "names": None},
        "next.reward": scalar("float32"), "next.done": scalar("bool"), "next.success": scalar("bool"),
        "timestamp": scalar("float32"),
        **{k: scalar("int64") for k in ("frame_index", "episode_index", "index", "task_index")},
    }
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": None, "total_episodes": len(episodes),
            "total_frames": n, "total_tasks": len(tasks), "chunks_size": 1000, "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200, "fps": fps, "splits": {"train": f"0:{len(episodes)}"},
            "data_path": DATA_PATH, "video_path": VIDEO_PATH, "features": features}
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    stats = {"observation.state": _stats(np.asarray(cols["observation.state"], np.float64)),
             "action": _stats(np.asarray(cols["action"], np.float64))}
    for cam in cams:
        px = np.concatenate([e.cameras[cam] for e in episodes]).reshape(-1, 3) / 255.0
        stats[f"observation.images.{cam}"] = {k: [[[v]] for v in vals] if isinstance(vals, list) and k != "count" else vals
                                             for k, vals in _stats(px).items()}
    (out / "meta" / "stats.json").write_text(json.dumps(stats, indent=4))
    return info


def _stats(x: np.ndarray) -> dict:
    """LeRobot's per-feature statistics over rows of ``x`` [N, D]."""
    q = {f"q{p:02d}": np.quantile(x, p / 100, axis=0).tolist() for p in (1, 10, 50, 90, 99)}
    return {"min": x.min(0).tolist(), "max": x.max(0).tolist(), "mean": x.mean(0).tolist(),
            "std": x.std(0).tolist(), "count": [int(len(x))], **q}


def _encode(path: Path, frames: np.ndarray, fps: int) -> None:
    """Frames uint8 [N, H, W, 3] as H.264 4:4:4 at quantiser 0, frame i at time i / fps."""
    encode_h264(path, frames, fps, "yuv444p", {"qp": "0", "preset": "veryfast", "g": "2"})


def encode_h264(path: Path, frames, fps: int, pix_fmt: str, options: dict | None = None) -> None:
    """Frames (each H×W×3 uint8, all one size) as an H.264 MP4 in ``pix_fmt``, frame i at time
    i / fps: the one H.264 writer, for datasets (lossless 4:4:4) and evaluation videos (4:2:0,
    which browsers play)."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as box:
        s = box.add_stream("libx264", rate=fps)
        s.width, s.height = int(frames[0].shape[1]), int(frames[0].shape[0])
        s.pix_fmt = pix_fmt
        if options:
            s.options = options
        for f in frames:
            for packet in s.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")):
                box.mux(packet)
        for packet in s.encode():
            box.mux(packet)


# ---------------------------------------------------------------------------------------------
# reading

def is_dataset(path: Path) -> bool:
    """Whether ``path`` is a LeRobotDataset directory."""
    return (Path(path) / "meta" / "info.json").is_file()


def read(root: Path, camera: str | None = None) -> list[Episode]:
    """The episodes of the LeRobotDataset (v3.0) at ``root``: its ``observation.state``,
    ``action``, the frames of ``camera`` (an ``observation.images.*`` key or its last part;
    default ``rgb`` if there is one, else the first), the task and, when the dataset has
    them, ``next.reward`` and ``next.success`` (an episode succeeded if a frame says so;
    without the column, every episode counts as a success, as in demonstration datasets)."""
    import pyarrow.parquet as pq

    root = Path(root)
    info = json.loads((root / "meta" / "info.json").read_text())
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3"):
        raise ValueError(f"{root}: LeRobotDataset {version or 'without a codebase_version'}; crl reads v3.0 "
                         "(convert a v2.1 dataset with lerobot's `convert_dataset_v21_to_v30`)")
    feats = info["features"]
    for need in ("observation.state", "action"):
        if need not in feats:
            raise ValueError(f"{root}: the dataset has no {need!r} feature (it has {', '.join(sorted(feats))})")
    images = [k for k, f in feats.items() if f.get("dtype") in ("video", "image") and k.startswith("observation.image")]
    if not images:
        raise ValueError(f"{root}: the dataset has no camera (observation.images.*)")
    key = _camera_key(images, camera, root)
    fps = float(info["fps"])
    tasks_df = pq.read_table(root / "meta" / "tasks.parquet").to_pydict()
    names = tasks_df.get("__index_level_0__") or tasks_df.get("task")
    task_of = dict(zip(tasks_df["task_index"], names))
    data = _concat([pq.read_table(p) for p in sorted(root.glob("data/*/*.parquet"))])
    eps = _concat([pq.read_table(p) for p in sorted(root.glob("meta/episodes/*/*.parquet"))])
    ep_index = np.asarray(data["episode_index"])
    order = np.argsort(np.asarray(data["index"]), kind="stable")
    state = np.asarray(data["observation.state"], np.float32)[order]
    action = np.asarray(data["action"], np.float32)[order]
    ep_index, task_index = ep_index[order], np.asarray(data["task_index"])[order]
    ts = np.asarray(data["timestamp"], np.float64)[order]
    reward = np.asarray(data["next.reward"], np.float32)[order] if "next.reward" in data else None
    success = np.asarray(data["next.success"], bool)[order] if "next.success" in data else None
    pixels = np.asarray(data[key])[order] if feats[key]["dtype"] == "image" else None
    frames_cache: dict[Path, dict[int, np.ndarray]] = {}
    out = []
    for row in range(len(eps["episode_index"])):
        e = int(eps["episode_index"][row])
        rows = np.flatnonzero(ep_index == e)
        if rows.size == 0:
            continue
        if pixels is not None:
            frames = np.stack([_image(p) for p in pixels[rows]])
        else:
            path = root / info["video_path"].format(video_key=key, chunk_index=int(eps[f"videos/{key}/chunk_index"][row]),
                                                    file_index=int(eps[f"videos/{key}/file_index"][row]))
            if path not in frames_cache:
                frames_cache[path] = _decode(path, fps)
            start = float(eps[f"videos/{key}/from_timestamp"][row])
            at = frames_cache[path]
            try:
                frames = np.stack([at[int(round((start + t) * fps))] for t in ts[rows]])
            except KeyError as err:
                raise ValueError(f"{path}: no frame at {err.args[0] / fps:.3f} s for episode {e}") from None
        meta = {k[4:]: eps[k][row] for k in eps if k.startswith("crl/")}
        ok = bool(success[rows].any()) if success is not None else bool(meta.get("success", True))
        out.append(Episode(instruction=str(task_of[int(task_index[rows[0]])]), state=state[rows], action=action[rows],
                           cameras={key.rsplit(".", 1)[-1]: frames}, reward=None if reward is None else reward[rows],
                           success=ok, meta=meta))
    return out


def _camera_key(images: list[str], camera: str | None, root: Path) -> str:
    if camera:
        for k in images:
            if k == camera or k.rsplit(".", 1)[-1] == camera:
                return k
        raise ValueError(f"{root}: no camera {camera!r}; it has {', '.join(images)}")
    return next((k for k in images if k.endswith(".rgb")), images[0])


def _concat(tables) -> dict:
    """Parquet tables with the same columns as one {column: list}."""
    out: dict[str, list] = {}
    for t in tables:
        for k, v in t.to_pydict().items():
            out.setdefault(k, []).extend(v)
    return out


def _image(cell) -> np.ndarray:
    """An ``image`` feature's cell ({"bytes": PNG/JPEG, "path": ...}) as uint8 [H, W, 3]."""
    import io

    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(cell["bytes"])).convert("RGB"))


def _decode(path: Path, fps: float) -> dict[int, np.ndarray]:
    """{frame number at ``fps``: uint8 [H, W, 3]} of every frame of an MP4."""
    import av

    out = {}
    with av.open(str(path)) as box:
        for frame in box.decode(video=0):
            out[int(round(float(frame.time) * fps))] = frame.to_ndarray(format="rgb24")
    return out


# ---------------------------------------------------------------------------------------------
# MCAP recordings -> episodes

def recorded_episodes(path: Path) -> list[dict]:
    """The episodes of one crl MCAP recording, in order: each episode's summary (``/episodes``:
    episode_id, task, instruction, init_state, stage, kind, success, ...) with its ``steps``
    (``/{task}/step``: tokens, logp, reward, proprio) and ``cameras`` ({name: uint8 [T, H, W, 3]},
    from ``/{task}/camera/{name}``). A file whose writer was killed is read up to its damaged
    end (the line says so)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        try:
            messages = list(make_reader(f).iter_messages())
        except Exception as e:  # an actor killed mid-write leaves a file without its summary
            print(f"[recordings] {Path(path).name}: read up to a damaged end ({type(e).__name__}: {e})", file=sys.stderr)
            f.seek(0)
            messages = _readable_prefix(f)
    out, frames, steps = [], {}, []
    for _schema, channel, message in messages:
        topic = channel.topic
        if "/camera/" in topic:
            m = json.loads(message.data)
            frames.setdefault(topic.rsplit("/", 1)[1], []).append(
                np.frombuffer(base64.b64decode(m["data"]), np.uint8).reshape(m["height"], m["width"], 3))
        elif topic.endswith("/step"):
            steps.append(json.loads(message.data))
        elif topic == "/episodes":
            e = json.loads(message.data)
            e.setdefault("stage", 0)
            e.setdefault("kind", "")
            e["steps"] = [s for s in steps if s["episode_id"] == e["episode_id"]]
            e["cameras"] = {k: np.stack(v) for k, v in frames.items()}
            out.append(e)
            frames, steps = {}, []
    return out


def _readable_prefix(f) -> list:
    """The messages of an MCAP file up to where it stops being readable."""
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    schemas, channels, out = {}, {}, []
    try:
        for r in StreamReader(f, skip_magic=False).records:
            if isinstance(r, Schema):
                schemas[r.id] = r
            elif isinstance(r, Channel):
                channels[r.id] = r
            elif isinstance(r, Message):
                ch = channels[r.channel_id]
                out.append((schemas.get(ch.schema_id), ch, r))
    except Exception:
        pass
    return out


def _executed(steps: list[dict]) -> np.ndarray:
    """The actions a recorded episode executed, float32 [T, 7]: each step's ``action`` (what
    the env stepped with, whatever the policy's head), else its tokens' bin centres."""
    if all(len(s.get("action") or []) for s in steps):
        return np.asarray([s["action"] for s in steps], np.float32)
    return tokens_to_actions(np.asarray([s["tokens"] for s in steps], np.int64))


def recorded(paths: list[Path], successful: bool = False) -> list[Episode]:
    """The episodes of crl's MCAP recordings (files, or directories of them, or run
    directories: their ``recordings/``), in recording order; only successful ones with
    ``successful``. An episode without camera frames (recorded by a suite without a
    camera) is skipped with a line that says so."""
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            files += sorted((p / "recordings" if (p / "recordings").is_dir() else p).glob("*.mcap"))
        elif p.is_file():
            files.append(p)
        else:
            raise FileNotFoundError(f"{p}: no such recording, recordings directory or run directory")
    out = []
    for path in files:
        for e in recorded_episodes(path):
            if not e["cameras"] or not e["steps"]:
                print(f"[export] {path.name}: episode {e['episode_id']} has no camera frames: skipped", file=sys.stderr)
            elif e["success"] or not successful:
                out.append(Episode(
                    instruction=e["instruction"],
                    state=np.asarray([s["proprio"] for s in e["steps"]], np.float32),
                    action=_executed(e["steps"]),
                    cameras=e["cameras"], reward=np.asarray([s["reward"] for s in e["steps"]], np.float32),
                    success=bool(e["success"]),
                    meta={"task": e["task"], "init_state": int(e["init_state"]), "episode_id": int(e["episode_id"]),
                          "kind": e["kind"], "stage": int(e["stage"])}))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m crl.lerobot", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    ex = sub.add_parser("export", help="recordings -> LeRobotDataset v3.0")
    ex.add_argument("paths", nargs="+", type=Path)
    ex.add_argument("--out", type=Path, required=True)
    ex.add_argument("--successful", action="store_true", help="only successful episodes")
    a = ap.parse_args(argv)
    try:
        episodes = recorded(a.paths, a.successful)
        info = write(a.out, episodes)
    except (FileExistsError, FileNotFoundError, ValueError) as e:
        print(f"export: {e}", file=sys.stderr)
        return 2
    tasks = sorted({e.instruction for e in episodes})
    print(f"{a.out}: LeRobotDataset {info['codebase_version']}, {info['total_episodes']} episodes, "
          f"{info['total_frames']} frames, {len(tasks)} tasks, cameras "
          f"{', '.join(k for k, f in info['features'].items() if f['dtype'] == 'video')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
