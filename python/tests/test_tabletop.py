"""Tests of the built-in MuJoCo ``tabletop`` suite: the task split, the scripted expert,
determinism, rendering and perturbations."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("mujoco")

from crl.envs import get_suite, make  # noqa: E402
from crl.envs import tabletop as T  # noqa: E402

SUITE = get_suite("tabletop")
ALL_TASKS = sorted(SUITE.tasks)


def _rollout(env, init_state: int, policy, seed: int = 0) -> tuple[bool, int]:
    """Runs one episode; returns (success, steps)."""
    env.reset(seed, init_state)
    info = {"success": False}
    for t in range(env.horizon):
        _, reward, done, info = env.step(policy(env))
        assert reward == float(info["success"])
        if done:
            return bool(info["success"]), t + 1
    return bool(info["success"]), env.horizon


def test_split():
    """At least 12 tasks, at least 4 held out, the held-out ones never train."""
    assert len(SUITE.tasks) >= 12
    assert len(SUITE.held_out) >= 4
    assert set(SUITE.train) | set(SUITE.held_out) == set(SUITE.tasks)
    assert not set(SUITE.train) & set(SUITE.held_out)
    train_instr = {SUITE.tasks[t].instruction for t in SUITE.train}
    for t in SUITE.held_out:
        assert SUITE.tasks[t].instruction not in train_instr
        # held-out tasks reuse words (skills, objects) seen in training
        words = set(" ".join(train_instr).split())
        assert set(SUITE.tasks[t].instruction.split()) <= words
    for spec in SUITE.tasks.values():
        assert spec.n_init_states == T.N_INIT == 128, "enough states to train on 16 and evaluate on 64 unseen"
        assert 40 <= spec.horizon <= 60


def test_unknown_task_and_perturbation():
    with pytest.raises(KeyError, match="place-red-bowl"):
        make("tabletop", "stack-the-moon")
    with pytest.raises(KeyError):
        T.make("stack-the-moon")
    with pytest.raises(ValueError, match="lighting") as err:
        T.make("place-red-bowl", perturbation={"wind": 1.0})
    assert "wind" in str(err.value)


@pytest.mark.parametrize("task", ALL_TASKS)
def test_expert_succeeds(task):
    """The scripted expert solves >= 95% of the task's 50 fixed initial states."""
    env = SUITE.make(task, render=False)
    wins = sum(_rollout(env, i, lambda e: e.expert_action())[0] for i in range(50))
    env.close()
    assert wins >= 48, f"{task}: expert {wins}/50"


def test_random_policy_rarely_succeeds():
    """Uniform random actions solve <= 10% of episodes (here: 8 states per task)."""
    rng = np.random.default_rng(0)
    wins = n = 0
    for task in ALL_TASKS:
        env = SUITE.make(task, render=False)
        for i in range(8):
            wins += _rollout(env, i, lambda e: rng.uniform(-1, 1, 7).astype(np.float32))[0]
            n += 1
    assert wins / n <= 0.10


def test_observation_and_frames():
    env = SUITE.make("place-red-bowl")
    obs = env.reset(0, 0)
    assert obs["rgb"].shape == (64, 64, 3) and obs["rgb"].dtype == np.uint8
    assert obs["proprio"].shape == (4,) and obs["proprio"].dtype == np.float32
    assert obs["instruction"] == env.instruction == "pick up the red cube and place it in the bowl"
    assert obs["rgb"].std() > 20, "blank frame"
    # the red cube is visible as red pixels
    r, g, b = (obs["rgb"][..., k].astype(int) for k in range(3))
    assert ((r > 150) & (g < 80) & (b < 80)).sum() >= 4
    frames = [obs["rgb"]]
    for _ in range(10):
        obs, *_ = env.step(env.expert_action())
        frames.append(obs["rgb"])
    assert not np.array_equal(frames[0], frames[-1]), "the gripper moved, the frame must change"
    env.close()
    small = SUITE.make("push-blue-left", image_size=32).reset(0, 1)
    assert small["rgb"].shape == (32, 32, 3) and small["rgb"].std() > 20


def test_deterministic_reset_and_episode():
    """Same (seed, init state) → same first frame byte for byte and the same episode."""
    a, b = SUITE.make("push-red-left"), SUITE.make("push-red-left")
    fa, fb = a.reset(3, 7), b.reset(3, 7)
    assert fa["rgb"].tobytes() == fb["rgb"].tobytes()
    rng = np.random.default_rng(1)
    acts = [rng.uniform(-1, 1, 7).astype(np.float32) for _ in range(15)]
    for act in acts:
        oa, ra, da, _ = a.step(act)
        ob, rb, db, _ = b.step(act)
        assert oa["rgb"].tobytes() == ob["rgb"].tobytes()
        assert oa["proprio"].tobytes() == ob["proprio"].tobytes()
        assert (ra, da) == (rb, db)
    # a reset of a used env reproduces the first frame too; other states differ
    assert a.reset(3, 7)["rgb"].tobytes() == fa["rgb"].tobytes()
    assert a.reset(3, 8)["rgb"].tobytes() != fa["rgb"].tobytes()


def test_init_states_are_fixed_and_distinct():
    s1, s2 = T._init_states("place-blue-bowl"), T._init_states("place-blue-bowl")
    assert len(s1) == T.N_INIT
    assert all(np.allclose(s1[i][0]["blue"], s2[i][0]["blue"]) for i in range(T.N_INIT))
    # every state is distinct from every other
    blue = np.array([s1[i][0]["blue"] for i in range(T.N_INIT)])
    gaps = np.sqrt(((blue[:, None] - blue[None]) ** 2).sum(-1)) + np.eye(T.N_INIT)
    assert gaps.min() > 1e-4
    assert not np.allclose(s1[0][0]["blue"], s1[1][0]["blue"])


@pytest.mark.parametrize("pert", [{"camera": 8.0}, {"camera": (0.0, 6.0)}, {"lighting": 0.5},
                                  {"base": 0.05}, {"base": (0.0, 0.03, -0.03)}])
def test_perturbations_change_the_frame(pert):
    ref = SUITE.make("place-green-plate").reset(0, 0)["rgb"]
    img = SUITE.make("place-green-plate", perturbation=pert).reset(0, 0)["rgb"]
    assert np.abs(img.astype(int) - ref.astype(int)).mean() > 0.5, pert


def test_envs_of_one_size_share_one_gl_context_and_draw_what_their_own_would():
    """Every env of one image size draws with the process's one GL context; each frame is byte
    for byte what a renderer of the env's own draws, under its own lights and camera."""
    import mujoco

    perts = ({}, {"lighting": 0.5}, {"camera": (8.0, 6.0)})
    envs = [SUITE.make("place-red-bowl", image_size=48, perturbation=p) for p in perts]
    frames = [e.reset(0, i)["rgb"] for i, e in enumerate(envs)]
    frames += [e.step(e.expert_action())[0]["rgb"] for e in envs]
    assert T._Frames.shared[48].users == len(envs)
    for i, e in enumerate(envs):
        own = mujoco.Renderer(e.model, 48, 48)
        own.update_scene(e.data, camera=e._camera)
        assert own.render().tobytes() == frames[len(envs) + i].tobytes(), perts[i]
        own.close()
    assert len({f.tobytes() for f in frames}) == len(frames), "each env's frame is its own"
    for e in envs:
        e.close()
    assert 48 not in T._Frames.shared, "the last env to close frees the context"
    # an env drawing again after close joins fresh frames
    again = envs[1].reset(0, 1)["rgb"]
    assert again.tobytes() == frames[1].tobytes()
    envs[1].close()


@pytest.mark.parametrize("name", ALL_TASKS)
def test_the_batched_layout_search_finds_the_layout_a_candidate_by_candidate_loop_finds(name):
    task = T.TASKS[name]
    seed = ("scene", "0") if task.skill == "place" else ("layout", name)
    rng = T._rng(*seed)
    while True:
        one_by_one = {o: np.array([rng.uniform(-0.22, 0.22), rng.uniform(-0.12, 0.14)]) for o in list(T.COLOURS) + list(T.CONTAINERS)}
        if T._valid(task, one_by_one):
            break
    batched = T._base_layout(task, T._rng(*seed))
    assert batched.keys() == one_by_one.keys()
    assert all(batched[o].tobytes() == one_by_one[o].tobytes() for o in batched), name


def test_place_tasks_share_one_scene_and_pushes_have_their_own():
    """LIBERO-Goal-style: every place task (held-out ones too) starts from the same 50 states,
    so only the instruction tells them apart; a push task's layout is its own."""
    objs = list(T.COLOURS) + list(T.CONTAINERS)
    red_bowl, red_plate = T._init_states("place-red-bowl"), T._init_states("place-red-plate")
    assert all(np.allclose(red_bowl[i][0][o], red_plate[i][0][o]) for i in range(50) for o in objs)
    push_l, push_r = T._init_states("push-red-left"), T._init_states("push-green-right")
    assert not np.allclose(push_l[0][0]["plate"], red_bowl[0][0]["plate"])
    assert not np.allclose(push_l[0][0]["plate"], push_r[0][0]["plate"])
    assert {"place-blue-plate", "place-yellow-bowl"} <= set(SUITE.train)   # colour ≠ target
