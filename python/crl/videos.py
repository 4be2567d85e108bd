"""Evaluation episodes as MP4 videos, from a run's MCAP recordings, linked from its report.

``python -m crl.videos RUN_DIR [--per-task N]`` (what ``coordinator videos RUN_DIR`` runs, and
what a run with ``actors.videos_per_eval = N`` runs at its end) reads ``RUN_DIR/recordings/*.mcap``,
takes the evaluation episodes of initial states 0..N-1 of every task and stage, writes each as
``RUN_DIR/videos/stage-{k}/{task}-state{s}.mp4`` (H.264 through PyAV, 20 frames/s: the
recording's 50 ms control step; frames scaled up to at least 128 px by repeating pixels) and
puts a "Videos" section in ``RUN_DIR/report.md``: a row per task, a column per stage, so that
what was forgotten can be seen. When an episode was evaluated twice (its actor died and the
work ran again), the lower episode id is kept.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from .lerobot import encode_h264, recorded_episodes

FPS = 20
MIN_SIDE = 128


def eval_episodes(recordings: Path, per_task: int) -> dict[tuple[int, str, int], dict]:
    """{(stage, task, init_state): {"episode_id", "success", "frames": [H×W×3 uint8]}} for the
    evaluation episodes of initial states below ``per_task`` in every recording (the first
    camera's frames)."""
    found: dict[tuple[int, str, int], dict] = {}
    for path in sorted(recordings.glob("*.mcap")):
        for e in recorded_episodes(path):
            key = (int(e["stage"]), e["task"], int(e["init_state"]))
            if e["kind"] == "eval" and e["init_state"] < per_task and e["cameras"]:
                if key not in found or e["episode_id"] < found[key]["episode_id"]:
                    found[key] = {"episode_id": e["episode_id"], "success": bool(e["success"]),
                                  "frames": next(iter(e["cameras"].values()))}
    return found


def write_mp4(path: Path, frames: list[np.ndarray]) -> None:
    """Frames (H×W×3 uint8) as an H.264 MP4, scaled up by an integer factor to ≥ MIN_SIDE
    (4:2:0 needs even sides: an odd one gets a black row or column)."""
    h, w, _ = frames[0].shape
    k = max(1, -(-MIN_SIDE // min(h, w)))
    height, width = h * k + (h * k) % 2, w * k + (w * k) % 2
    big = [np.pad(img.repeat(k, 0).repeat(k, 1), ((0, height - h * k), (0, width - w * k), (0, 0))) for img in frames]
    encode_h264(path, big, FPS, "yuv420p")


def report_section(videos: dict[tuple[int, str, int], Path], run_dir: Path) -> str:
    """The report's "Videos" section: a row per task, a column per stage, a link per state."""
    stages = sorted({s for s, _, _ in videos})
    tasks = sorted({t for _, t, _ in videos})
    lines = ["## Videos", "", "Evaluation episodes (✓ success, ✗ failure), one column per stage "
             "(stage 0: the base).", "", "| task | " + " | ".join(f"stage {s}" for s in stages) + " |",
             "| --- |" + " --- |" * len(stages)]
    for t in tasks:
        cells = []
        for s in stages:
            links = [f"[state {i} {'✓' if ok else '✗'}]({p.relative_to(run_dir)})"
                     for (s2, t2, i), (p, ok) in sorted(videos.items()) if (s2, t2) == (s, t)]
            cells.append(" ".join(links) or "–")
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def put_section(report: Path, section: str) -> None:
    """Replaces the report's "## Videos" section (or appends it)."""
    text = report.read_text() if report.exists() else ""
    start = text.find("## Videos\n")
    if start >= 0:
        end = text.find("\n## ", start + 1)
        text = text[:start] + section + (text[end + 1:] if end >= 0 else "")
    else:
        text = text.rstrip("\n") + "\n\n" + section
    report.write_text(text)


def render(run_dir: Path, per_task: int) -> dict:
    """Writes every video and the report section; returns {(stage, task, state): (path, success)}."""
    episodes = eval_episodes(run_dir / "recordings", per_task)
    videos = {}
    for (stage, task, state), e in sorted(episodes.items()):
        path = run_dir / "videos" / f"stage-{stage}" / f"{task}-state{state}.mp4"
        write_mp4(path, e["frames"])
        videos[(stage, task, state)] = (path, e["success"])
    if videos:
        put_section(run_dir / "report.md", report_section(videos, run_dir))
    return videos


def main(argv=None) -> None:
    """``python -m crl.videos RUN_DIR [--per-task N]``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--per-task", type=int, default=1, help="episodes per task and stage (initial states 0..N-1)")
    a = ap.parse_args(argv)
    run_dir = Path(a.run_dir)
    if not (run_dir / "recordings").is_dir():
        raise SystemExit(f"{run_dir / 'recordings'} does not exist: record the run with actors.videos_per_eval = N "
                         "(or actors.record = true)")
    videos = render(run_dir, a.per_task)
    if not videos:
        raise SystemExit(f"no evaluation episode with frames in {run_dir / 'recordings'}: the run was recorded "
                         "without actors.videos_per_eval (training episodes only)")
    print(f"[videos] {len(videos)} videos in {run_dir / 'videos'}, linked from {run_dir / 'report.md'}")


if __name__ == "__main__":
    main()
