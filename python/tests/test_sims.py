"""Smoke tests of the optional simulator suites (robosuite, LIBERO, ManiSkill, RoboCasa).

Each suite lives in a venv of its own; run this file with that venv's interpreter
(``scripts/test-sims.sh`` runs it in every ``.venv-*`` that exists). A suite whose simulator
is not importable here is skipped with the ``make setup-*`` command that installs it.

For every task of every importable suite: build the env, reset to initial states 0 and 1
(the same initial state twice gives the same first frame and proprio), step a few random
actions, check observation shapes and dtypes, that frames are not blank, that ``success`` is a
bool and that the held-out tasks are disjoint from the training ones.

``CRL_SIMS_QUICK=1`` tests only the first training and first held-out task of each suite
(LIBERO builds an env in 5-16 s and steps at a few steps/s on a CPU).
"""
from __future__ import annotations

import os

import numpy as np
import pytest

from crl.envs import ACTION_DIM, get_suite, suite_names

IMAGE = 64
N_STEPS = 4

# suite -> (python module that must import, the make target that installs it)
NEEDS = {
    "robosuite": ("crl.envs.robosuite_suite", "make setup-robosuite (.venv-robosuite)"),
    "libero_spatial": ("crl.envs.libero_suite", "make setup-libero (.venv-libero)"),
    "libero_object": ("crl.envs.libero_suite", "make setup-libero (.venv-libero)"),
    "libero_10": ("crl.envs.libero_suite", "make setup-libero (.venv-libero)"),
    "maniskill": ("crl.envs.maniskill_suite", "make setup-maniskill (.venv-maniskill)"),
}
# extra options per suite for the smoke test (LIBERO: fewer settle steps, it is slow)
OPTS = {"libero_spatial": {"settle_steps": 2}, "libero_object": {"settle_steps": 2},
        "libero_10": {"settle_steps": 2}}


def _suite_or_reason(name: str):
    module, target = NEEDS[name]
    try:
        return get_suite(name), None
    except ImportError as e:
        hint = "" if target.split(" (")[0] in str(e) else f"; run `{target}`"
        return None, f"{name}: not importable in this interpreter: {e}{hint}"


def _params():
    quick = os.environ.get("CRL_SIMS_QUICK") == "1"
    out = []
    for name in NEEDS:
        s, why = _suite_or_reason(name)
        if s is None:
            out.append(pytest.param(name, None, marks=pytest.mark.skip(reason=why), id=f"{name}-skipped"))
            continue
        tasks = s.train[:1] + s.held_out[:1] if quick else s.train + s.held_out
        out += [pytest.param(name, t, id=f"{name}-{t[:60]}") for t in tasks]
    return out


def test_registered():
    for name in [*NEEDS, "robocasa"]:
        assert name in suite_names()


def test_robocasa_says_what_is_missing():
    with pytest.raises(RuntimeError) as e:
        get_suite("robocasa")
    msg = str(e.value)
    assert "assets" in msg and "download_kitchen_assets" in msg


@pytest.mark.parametrize("name", list(NEEDS))
def test_split(name):
    s, why = _suite_or_reason(name)
    if s is None:
        pytest.skip(why)
    assert s.train and s.held_out
    assert not set(s.train) & set(s.held_out), "a held-out task is also a training task"
    assert set(s.train) | set(s.held_out) <= set(s.tasks)
    for t in s.tasks.values():
        assert t.instruction and t.n_init_states >= 2 and t.horizon > 0
    if name.startswith("libero"):
        assert len(s.train) == 5 and len(s.held_out) == 5   # the paper's split


def test_libero_30_is_the_three_suites_in_sequence():
    """The paper's 30-task sequence: every task of spatial, object and long, in that order,
    each env built from its own suite (tasks here are not re-run: test_task covers them)."""
    try:
        s = get_suite("libero_30")
    except ImportError as e:
        pytest.skip(f"libero_30: {e}; run `make setup-libero` (.venv-libero)")
    parts = [get_suite(n) for n in ("libero_spatial", "libero_object", "libero_10")]
    assert s.train == [t for p in parts for t in p.train + p.held_out] and len(s.train) == 30
    assert s.held_out == []
    env = s.make(parts[2].held_out[0], image_size=IMAGE, settle_steps=2)
    try:
        assert env.suite == "libero_10" and env.horizon == parts[2].task(parts[2].held_out[0]).horizon
        _check_obs(env.reset(seed=0, init_state=0), env.instruction)
    finally:
        env.close()


def _check_obs(o: dict, instruction: str):
    rgb = o["rgb"]
    assert rgb.dtype == np.uint8 and rgb.shape == (IMAGE, IMAGE, 3)
    assert rgb.std() > 3.0 and int(rgb.max()) - int(rgb.min()) > 30, "blank frame"
    p = o["proprio"]
    assert p.dtype == np.float32 and p.ndim == 1 and p.size >= 3 and np.all(np.isfinite(p))
    assert o["instruction"] == instruction


@pytest.mark.parametrize("name,task", _params())
def test_task(name, task):
    s = get_suite(name)
    spec = s.task(task)
    env = s.make(task, image_size=IMAGE, **OPTS.get(name, {}))
    try:
        assert env.task == task and env.instruction == spec.instruction and env.horizon > 0
        o0 = env.reset(seed=0, init_state=0)
        _check_obs(o0, spec.instruction)
        rng = np.random.default_rng(0)
        for _ in range(N_STEPS):
            a = rng.uniform(-1, 1, ACTION_DIM).astype(np.float32)
            o, r, done, info = env.step(a)
            _check_obs(o, spec.instruction)
            assert isinstance(info["success"], bool)
            assert isinstance(r, float) and isinstance(done, bool)
        last = o
        o1 = env.reset(seed=0, init_state=1)
        _check_obs(o1, spec.instruction)
        o0b = env.reset(seed=0, init_state=0)
        np.testing.assert_array_equal(o0b["rgb"], o0["rgb"])
        np.testing.assert_allclose(o0b["proprio"], o0["proprio"], atol=1e-6)
        assert not np.array_equal(o1["rgb"], o0["rgb"]), "initial states 0 and 1 look the same"
        # same initial state and actions -> the same episode (no state left from the last one)
        rng = np.random.default_rng(0)
        for _ in range(N_STEPS):
            o, _, _, _ = env.step(rng.uniform(-1, 1, ACTION_DIM).astype(np.float32))
        np.testing.assert_array_equal(o["rgb"], last["rgb"])
        np.testing.assert_allclose(o["proprio"], last["proprio"], atol=1e-5)
    finally:
        env.close()


_DIGEST = """
import hashlib, sys
from crl.envs import get_suite
s = get_suite(sys.argv[1])
env = s.make(sys.argv[2], image_size={image}, **{opts!r})
o = env.reset(seed=0, init_state=3)
print(hashlib.md5(o["rgb"].tobytes() + o["proprio"].tobytes()).hexdigest())
env.close()
"""


@pytest.mark.parametrize("name", list(NEEDS))
def test_init_state_same_in_another_process(name):
    """Initial state k is a function of (task, k) only, not of the process (a robosuite model
    drawn from numpy's global generator at build time once broke this)."""
    import hashlib
    import subprocess
    import sys

    s, why = _suite_or_reason(name)
    if s is None:
        pytest.skip(why)
    task = s.train[0]
    code = _DIGEST.format(image=IMAGE, opts=OPTS.get(name, {}))
    env_vars = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    out = subprocess.run([sys.executable, "-c", code, name, task], capture_output=True, text=True,
                         env=env_vars, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    theirs = out.stdout.strip().splitlines()[-1]
    env = s.make(task, image_size=IMAGE, **OPTS.get(name, {}))
    try:
        o = env.reset(seed=0, init_state=3)
        mine = hashlib.md5(o["rgb"].tobytes() + o["proprio"].tobytes()).hexdigest()
    finally:
        env.close()
    assert mine == theirs


def test_a_libero_rollout_recorded_as_libero_records_its_demos_reads_back_as_crls_env_saw_it(tmp_path):
    """A rollout of a real LIBERO env, stored as LIBERO's create_dataset.py stores its
    demonstrations (its observation keys, robosuite's own ``quat2axisangle`` for the
    end-effector orientation, LIBERO's OpenGL image convention, the attributes LIBERO's own
    ``get_dataset_info`` reads), comes back through ``crl.demos.read_libero`` as the
    observations crl's LIBERO env gave at the same steps: frames flipped the same way, the
    same proprio (the quaternion up to its sign), the same actions and instruction."""
    s, why = _suite_or_reason("libero_spatial")
    if s is None:
        pytest.skip(why)
    import json

    import h5py
    from libero.libero.utils.dataset_utils import get_dataset_info
    from robosuite.utils import transform_utils

    from crl import demos

    task = s.train[0]
    env = s.make(task, image_size=IMAGE, **OPTS["libero_spatial"])
    raw: list[dict] = []
    step = env.env.step
    env.env.step = lambda a: (lambda out: (raw.append(out[0]), out)[1])(step(a))
    try:
        seen, actions = [env.reset(0, 0)], []
        del raw[:-1]   # the last settle step's observation is the reset's: the demonstration starts there
        rng = np.random.default_rng(0)
        for _ in range(N_STEPS):
            a = rng.uniform(-1, 1, ACTION_DIM)
            actions.append(a)
            seen.append(env.step(a)[0])
    finally:
        env.close()
    obs, seen = raw[:-1], seen[:-1]   # each stored step: the observation its action was taken in
    path = tmp_path / f"{task}_demo.hdf5"
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps({"problem_name": "libero_tabletop_manipulation",
                                                 "domain_name": "libero", "language_instruction": env.instruction})
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": task, "env_kwargs": {}})
        data.attrs["macros_image_convention"] = "opengl"
        g = data.create_group("demo_0")
        g.attrs["num_samples"] = len(obs)
        g.create_dataset("actions", data=np.stack(actions))
        o = g.create_group("obs")
        o.create_dataset("agentview_rgb", data=np.stack([x["agentview_image"] for x in obs]))
        o.create_dataset("ee_pos", data=np.stack([x["robot0_eef_pos"] for x in obs]))
        o.create_dataset("ee_ori", data=np.stack([transform_utils.quat2axisangle(x["robot0_eef_quat"]) for x in obs]))
        o.create_dataset("gripper_states", data=np.stack([x["robot0_gripper_qpos"] for x in obs]))
        o.create_dataset("joint_states", data=np.stack([x["robot0_joint_pos"] for x in obs]))
    get_dataset_info(str(path), verbose=False)   # LIBERO's own reader takes the file
    (e,) = demos.read_libero(path)
    assert e.instruction == env.instruction
    assert np.array_equal(e.action, np.stack(actions).astype(np.float32))
    assert np.array_equal(e.cameras["rgb"], np.stack([x["rgb"] for x in seen])), "the frames crl's env showed"
    proprio = np.stack([x["proprio"] for x in seen])
    assert np.allclose(e.state[:, :3], proprio[:, :3]) and np.allclose(e.state[:, 7:], proprio[:, 7:])
    assert np.allclose(np.abs((e.state[:, 3:7] * proprio[:, 3:7]).sum(1)), 1.0, atol=1e-5), "the same orientation"
