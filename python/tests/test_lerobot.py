"""LeRobotDataset v3.0 out and in, LIBERO's HDF5 demonstrations in, and ``suite.demos`` feeding
every consumer of demonstrations: crl writes a dataset that crl and the ``lerobot`` package
read back the same, and a dataset or a LIBERO file replaces the scripted expert."""
from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import h5py
import numpy as np
import pytest

from crl import demos, lerobot
from crl.config import default_config
from crl.envs import make
from crl.policies.base import actions_to_tokens, tokens_to_actions
from crl.policies.checkpoint import base_key, demos_fingerprint
from crl.rollout import collect_demos

ROOT = Path(__file__).resolve().parents[2]
LEROBOT_PY = ROOT / ".venv-lerobot" / "bin" / "python"


def synthetic(n: int = 3, seed: int = 0) -> list[lerobot.Episode]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        T = 4 + i
        out.append(lerobot.Episode(
            instruction=["pick up the cube", "place the cube"][i % 2], state=rng.normal(size=(T, 5)).astype(np.float32),
            action=tokens_to_actions(rng.integers(0, 256, (T, 7))), cameras={"rgb": rng.integers(0, 256, (T, 16, 16, 3), dtype=np.uint8)},
            reward=(np.arange(T) == T - 1).astype(np.float32), success=i != 1, meta={"task": f"task-{i % 2}", "init_state": i}))
    return out


def test_a_written_dataset_reads_back_the_same_in_crl_and_in_lerobot(tmp_path):
    eps = synthetic()
    info = lerobot.write(tmp_path / "ds", eps)
    assert info["codebase_version"] == "v3.0" and info["total_frames"] == sum(map(len, eps))
    with pytest.raises(FileExistsError):
        lerobot.write(tmp_path / "ds", eps)
    small = synthetic(1)[0]
    small.cameras["rgb"] = small.cameras["rgb"][:, :8, :8]
    with pytest.raises(ValueError, match="frame size"):
        lerobot.write(tmp_path / "mixed", [eps[0], small])
    back = lerobot.read(tmp_path / "ds")
    assert [e.instruction for e in back] == [e.instruction for e in eps]
    for a, b in zip(eps, back):
        assert np.array_equal(a.state, b.state) and np.array_equal(a.action, b.action)
        assert np.array_equal(actions_to_tokens(b.action), actions_to_tokens(a.action)), "tokens survive the bin centres"
        assert a.success == b.success and b.meta["task"] == a.meta["task"] and b.meta["init_state"] == a.meta["init_state"]
        # H.264 4:4:4 at quantiser 0: only RGB <-> YUV rounding
        assert np.abs(a.cameras["rgb"].astype(int) - b.cameras["rgb"].astype(int)).max() <= 3

    if not LEROBOT_PY.exists():
        pytest.skip("no .venv-lerobot: `scripts/setup.sh --tests` (what `make test` runs) makes it")
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_CACHE": str(tmp_path / "hf"), "PYTHONPATH": ""}
    r = subprocess.run([str(LEROBOT_PY), str(Path(__file__).parent / "lerobot_readback.py"), str(tmp_path / "ds")],
                       capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    seen = json.loads(r.stdout.strip().splitlines()[-1])
    assert (seen["len"], seen["episodes"], seen["fps"], seen["backend"]) == (info["total_frames"], 3, 20, "torchcodec")
    assert seen["tasks"] == ["pick up the cube", "place the cube"]
    flat = [(e, t) for e in eps for t in range(len(e))]
    for item, (e, t) in zip(seen["items"], flat):
        assert item["task"] == e.instruction and item["frame_index"] == t
        assert np.allclose(item["observation.state"], e.state[t]) and np.allclose(item["action"], e.action[t])
        frame = np.round(np.asarray(item["observation.images.rgb"]) * 255).transpose(1, 2, 0)
        assert np.abs(frame - e.cameras["rgb"][t]).max() <= 3, "lerobot decodes the frame crl wrote"
        assert item["next.success"] == (e.success and t == len(e) - 1)


def quat2axisangle(q: np.ndarray) -> np.ndarray:
    """robosuite's ``transform_utils.quat2axisangle`` (xyzw), what LIBERO stores as ee_ori."""
    q = q.copy()
    q[3] = np.clip(q[3], -1.0, 1.0)
    den = np.sqrt(1.0 - q[3] * q[3])
    if np.isclose(den, 0.0):
        return np.zeros(3)
    return (q[:3] * 2.0 * np.arccos(q[3])) / den


def write_libero(path: Path, instruction: str, demos_: list[dict], convention: str | None = "opengl") -> None:
    """A demonstration file in LIBERO's layout (create_dataset.py): data.attrs, demo_{i}/obs/*."""
    with h5py.File(path, "w") as h:
        data = h.create_group("data")
        data.attrs["problem_info"] = json.dumps({"problem_name": "libero_tabletop_manipulation", "domain_name": "x",
                                                 "language_instruction": instruction})
        if convention:
            data.attrs["macros_image_convention"] = convention
        for i, d in enumerate(demos_):
            g = data.create_group(f"demo_{[1, 0, 2][i]}")  # not in file order: demo_1 before demo_0
            g.create_dataset("actions", data=d["actions"])
            g.create_dataset("rewards", data=(np.arange(len(d["actions"])) == len(d["actions"]) - 1).astype(np.uint8))
            o = g.create_group("obs")
            o.create_dataset("agentview_rgb", data=d["rgb"])
            o.create_dataset("ee_pos", data=d["pos"])
            o.create_dataset("ee_ori", data=np.stack([quat2axisangle(q) for q in d["quat"]]))
            o.create_dataset("gripper_states", data=d["grip"])


def test_libero_hdf5_demonstrations_read_as_crls_libero_suite_observes(tmp_path):
    rng = np.random.default_rng(1)
    made = []
    for T in (3, 5):
        quat = rng.normal(size=(T, 4))
        quat /= np.linalg.norm(quat, axis=1, keepdims=True)
        made.append({"actions": rng.uniform(-1, 1, (T, 7)).astype(np.float32), "rgb": rng.integers(0, 256, (T, 8, 8, 3), dtype=np.uint8),
                     "pos": rng.normal(size=(T, 3)), "quat": quat, "grip": rng.normal(size=(T, 2))})
    f = tmp_path / "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5"
    write_libero(f, "turn on the stove", made)
    eps = demos.read_libero(tmp_path)
    assert [len(e) for e in eps] == [5, 3], "demo_0, demo_1 in number order"
    order = [made[1], made[0]]
    for e, d in zip(eps, order):
        assert e.instruction == "turn on the stove" and e.success
        assert np.array_equal(e.cameras["rgb"], d["rgb"][:, ::-1]), "OpenGL's upside-down frames are flipped"
        assert np.allclose(e.state[:, :3], d["pos"]) and np.allclose(e.state[:, 7:], d["grip"])
        q = e.state[:, 3:7]
        assert np.allclose(np.abs((q * d["quat"]).sum(1)), 1.0, atol=1e-5), "the end-effector quaternion comes back"
        assert np.array_equal(e.action, d["actions"])
    # Without problem_info, LIBERO's fallback: the file name's words after SCENEn_.
    write_libero(tmp_path / "other" / "x.hdf5" if (tmp_path / "other").mkdir() is None else None, "", made[:1], convention="opencv")
    (e,) = demos.read_libero(tmp_path / "other" / "x.hdf5")
    assert np.array_equal(e.cameras["rgb"], made[0]["rgb"]), "opencv frames are kept as they are"
    g = tmp_path / "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket_demo.hdf5"
    write_libero(g, "", made[:1])
    assert demos.read_libero(g)[0].instruction == "put both the alphabet soup and the tomato sauce in the basket"


def fixture_config(**suite) -> dict:
    return default_config(run__seed=0, suite={"name": "fixture", "image_size": 16, **suite})


def expert_episodes(tasks: list[str], per_task: int, size: int = 16) -> list[lerobot.Episode]:
    """Scripted-expert episodes of the fixture suite, as a dataset holds them."""
    out = []
    for task in tasks:
        env = make("fixture", task, image_size=size)
        for i in range(per_task):
            obs, rows, ok = env.reset(i, i), [], False
            for _ in range(env.horizon):
                a = tokens_to_actions(actions_to_tokens(env.expert_action()))
                rows.append((obs["rgb"], obs["proprio"], a))
                obs, _, done, info = env.step(a)
                ok = ok or info["success"]
                if done:
                    break
            out.append(lerobot.Episode(instruction=env.instruction, state=np.stack([r[1] for r in rows]),
                                       action=np.stack([r[2] for r in rows]), cameras={"rgb": np.stack([r[0] for r in rows])},
                                       success=ok, meta={"task": task, "init_state": i}))
    return out


def test_suite_demos_replace_the_scripted_expert_for_every_consumer(tmp_path):
    eps = expert_episodes(["reach-left", "reach-right"], 3)
    eps[0].success = False  # a failed episode is no demonstration
    lerobot.write(tmp_path / "ds", eps)
    cfg = fixture_config(demos=str(tmp_path / "ds"))
    got = collect_demos(cfg, ["reach-left", "reach-right"], 2, noise=0.5, seed=9, progress=lambda *_: None)
    want = [e for t in ("reach-left", "reach-right") for e in [e for e in eps if e.success and e.meta["task"] == t][:2]]
    assert [e.meta["init_state"] for e in want] == [1, 2, 0, 1], "the first two successful ones of each task"
    assert got["episodes"] == 4 and got["task"] == [e.meta["task"] for e in want for _ in range(len(e))]
    assert np.array_equal(got["tokens"], np.concatenate([actions_to_tokens(e.action) for e in want]))
    assert np.abs(got["rgb"].astype(int) - np.concatenate([e.cameras["rgb"] for e in want]).astype(int)).max() <= 3
    assert np.array_equal(got["proprio"], np.concatenate([e.state for e in want]))
    # The base built from them is another base than the expert's.
    assert base_key(cfg)["demos"] == demos_fingerprint(tmp_path / "ds") and "demos" not in base_key(fixture_config())
    # Frames of another size are resized to the suite's.
    big = fixture_config(demos=str(tmp_path / "ds"), image_size=8)
    assert demos.load(big, ["reach-left"], 1)["rgb"].shape[1:] == (8, 8, 3)

    with pytest.raises(ValueError, match="no successful demonstration of reach-up"):
        collect_demos(cfg, ["reach-up"], 1, 0.0, 0, progress=lambda *_: None)
    with pytest.raises(FileNotFoundError, match="suite.demos"):
        collect_demos(fixture_config(demos=str(tmp_path / "nowhere")), ["reach-left"], 1, 0.0, 0)
    other = expert_episodes(["reach-left"], 1)
    other[0].state = np.concatenate([other[0].state, other[0].state], 1)
    lerobot.write(tmp_path / "wide", other)
    with pytest.raises(ValueError, match="4 values per step, the suite's observations have 4|8 values per step"):
        collect_demos(fixture_config(demos=str(tmp_path / "wide")), ["reach-left"], 1, 0.0, 0, progress=lambda *_: None)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="neither a LeRobotDataset"):
        demos.load(fixture_config(demos=str(tmp_path / "empty")), ["reach-left"], 1)


@pytest.mark.skipif(not os.environ.get("CRL_LIBERO_DEMOS"),
                    reason="LIBERO's demonstration files are not obtainable offline: set CRL_LIBERO_DEMOS=DIR "
                           "(e.g. its libero_spatial/ folder of *_demo.hdf5) to read them")
def test_libero_real_demonstration_files_read_as_the_suite_observes():
    eps = demos.read_libero(Path(os.environ["CRL_LIBERO_DEMOS"]))
    assert eps, "no demonstrations in the files"
    for e in eps:
        assert e.instruction and e.state.shape[1] == 9 and e.action.shape[1] == 7 and len(e) > 0
        assert np.allclose(np.linalg.norm(e.state[:, 3:7], axis=1), 1.0, atol=1e-4), "unit quaternions"
        assert np.abs(e.action).max() <= 1.0 + 1e-6 and e.cameras["rgb"].dtype == np.uint8


def test_an_evaluation_video_is_scaled_to_even_sides_and_keeps_every_frame(tmp_path):
    import av

    from crl.videos import MIN_SIDE, write_mp4

    frames = [np.full((9, 15, 3), 40 * i, np.uint8) for i in range(5)]
    write_mp4(tmp_path / "v.mp4", frames)
    with av.open(str(tmp_path / "v.mp4")) as box:
        got = [f.to_ndarray(format="rgb24") for f in box.decode(video=0)]
    k = -(-MIN_SIDE // 9)
    assert len(got) == 5 and got[0].shape == (9 * k + (9 * k) % 2, 15 * k + (15 * k) % 2, 3)
    assert all(abs(g[: 9 * k, : 15 * k].mean() - 40 * i) <= 3 for i, g in enumerate(got)), [g.mean() for g in got]
