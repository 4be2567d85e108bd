"""Episodes of a policy in a suite's simulators: building envs, lockstep rollouts, greedy
evaluation and scripted-expert demonstrations (or demonstrations from files: :mod:`crl.demos`).

What the plain GRPO loop (:mod:`crl.rl_loop`), the base's pretraining (:mod:`crl.pretrain`),
the demonstration-based methods (``er``, ``sft``) and the analysis share; the distributed
system's actors run their episodes in Rust through :mod:`crl.engine` instead.
"""
from __future__ import annotations

import numpy as np

from . import demos
from .envs import make
from .policies.base import actions_to_tokens, as_chunks, decision_seed, stack_obs
from .policies.checkpoint import demos_source


def make_envs(config: dict, task: str, k: int, processes: int = 1) -> "Envs":
    """``k`` envs of ``task`` as the config sets them up (image size, horizon, perturbation):
    in this process, or with ``processes`` > 1 spread over that many worker processes."""
    if processes > 1:
        return ProcessEnvs(config, task, k, processes)
    return Envs([_make_env(config, task) for _ in range(k)])


def _make_env(config: dict, task: str):
    """One env of ``task`` as the config sets it up."""
    s = config["suite"]
    pert = (s.get("perturbations") or {}).get(task)
    return make(s["name"], task, image_size=int(s.get("image_size") or 64),
                horizon=int(s.get("horizon") or 0), perturbation=pert)


class Envs:
    """Envs of one task stepped as a batch: what :func:`run_episodes` drives. This one holds
    them in this process and steps them one after another."""

    def __init__(self, envs: list):
        self.envs = envs

    def __len__(self) -> int:
        return len(self.envs)

    def reset(self, jobs: list[tuple[int, int, int]]) -> list[dict]:
        """[(env index, episode seed, initial state)] -> their first observations."""
        return [self.envs[i].reset(seed, init) for i, seed, init in jobs]

    def step(self, idx: list[int], actions) -> list[tuple[dict, float, bool, dict]]:
        """One action for each env in ``idx`` -> (obs, reward, done, info) for each."""
        return [self.envs[i].step(a) for i, a in zip(idx, actions)]

    def close(self) -> None:
        """Frees every simulator."""
        for e in self.envs:
            e.close()


class ProcessEnvs(Envs):
    """The same batch, its envs split over worker processes that step in parallel (the
    simulators' physics and rendering, not the policy, are a rollout's cost on CPU: ~10 ms a
    step at 32² against ~1 ms per env for a batched forward). Workers import the simulator,
    never torch; they are spawned, not forked, so no GL or torch state is inherited."""

    def __init__(self, config: dict, task: str, k: int, processes: int):
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        n = max(1, min(processes, k))
        self.owner = [(i % n, i // n) for i in range(k)]  # env i -> (worker, its slot there)
        self.pipes, self.procs = [], []
        for w in range(n):
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_env_worker, args=(child, config, task, len(range(w, k, n))), daemon=True)
            p.start()
            child.close()
            self.pipes.append(parent)
            self.procs.append(p)
        built = [pipe.recv() for pipe in self.pipes]
        failed = [why for ok, why in built if not ok]
        if failed:
            self.close()
            raise RuntimeError(f"an env worker process failed: {failed[0]}")

    def __len__(self) -> int:
        return len(self.owner)

    def _answer(self, pipe):
        ok, value = pipe.recv()
        if not ok:
            raise RuntimeError(f"an env worker process failed: {value}")
        return value

    def _scatter(self, cmd: str, rows: list[tuple[int, tuple]]) -> list:
        """Sends each worker its rows [(env index, args)], then gathers the answers in order."""
        per = {}
        for pos, (i, args) in enumerate(rows):
            w, slot = self.owner[i]
            per.setdefault(w, []).append((pos, slot, args))
        for w, items in per.items():
            self.pipes[w].send((cmd, [(slot, args) for _, slot, args in items]))
        out = [None] * len(rows)
        for w, items in per.items():
            for (pos, _, _), value in zip(items, self._answer(self.pipes[w])):
                out[pos] = value
        return out

    def reset(self, jobs):
        return self._scatter("reset", [(i, (seed, init)) for i, seed, init in jobs])

    def step(self, idx, actions):
        return self._scatter("step", [(i, (np.asarray(a),)) for i, a in zip(idx, actions)])

    def close(self) -> None:
        for pipe, p in zip(self.pipes, self.procs):
            try:
                pipe.send(("close", []))
                pipe.close()
            except OSError:
                pass
            p.join(timeout=10)
            if p.is_alive():
                p.kill()


def _env_worker(pipe, config: dict, task: str, k: int) -> None:
    """A :class:`ProcessEnvs` worker: its ``k`` envs as an :class:`Envs`, answering
    reset/step/close for them."""
    try:
        local = Envs([_make_env(config, task) for _ in range(k)])
        pipe.send((True, None))
    except Exception as e:  # the parent raises it with the worker's message
        pipe.send((False, f"{type(e).__name__}: {e}"))
        return
    while True:
        try:
            cmd, rows = pipe.recv()
        except EOFError:
            cmd, rows = "close", []
        if cmd == "close":
            local.close()
            return
        try:
            if cmd == "reset":
                value = local.reset([(slot, int(seed), int(init)) for slot, (seed, init) in rows])
            else:
                value = local.step([slot for slot, _ in rows], [a for _, (a,) in rows])
            pipe.send((True, value))
        except Exception as e:
            pipe.send((False, f"{type(e).__name__}: {e}"))


def run_episodes(policy, envs: Envs, jobs: list[tuple[int, int]], greedy: bool, record: bool = False) -> list[dict]:
    """Runs ``jobs`` = [(init_state, episode_seed), ...] on ``envs`` in waves of len(envs), all
    active envs deciding together with one batched ``policy.act``, each episode sampling from
    its own stream (:func:`~crl.policies.base.decision_seed`, as an actor's do); each
    env then executes its decision's chunk of H actions step by step, stopping inside the
    chunk when its episode ends. Returns one dict per job: success, length (env steps), and with ``record`` one row
    per decision of rgb/proprio/instruction/tokens/logp plus ``decision_steps``."""
    out: list[dict] = []
    for w0 in range(0, len(jobs), len(envs)):
        wave = jobs[w0:w0 + len(envs)]
        first = envs.reset([(i, int(ep_seed), int(init)) for i, (init, ep_seed) in enumerate(wave)])
        eps = [{"init_state": int(init), "seed": int(ep_seed), "obs": o, "done": False,
                "success": False, "length": 0, "return": 0.0, "rgb": [], "proprio": [],
                "instruction": [], "tokens": [], "logp": [], "decision_steps": []}
               for (init, ep_seed), o in zip(wave, first)]
        while True:
            active = [i for i, e in enumerate(eps) if not e["done"]]
            if not active:
                break
            obs = stack_obs([eps[i]["obs"] for i in active])
            seeds = [decision_seed(eps[i]["seed"], len(eps[i]["decision_steps"])) for i in active]
            tokens, logp, actions = policy.act(obs, greedy, None if greedy else seeds)
            actions = as_chunks(actions)
            for j, i in enumerate(active):
                e = eps[i]
                if record:
                    e["rgb"].append(obs["rgb"][j]); e["proprio"].append(obs["proprio"][j])
                    e["instruction"].append(obs["instruction"][j]); e["tokens"].append(tokens[j])
                    e["logp"].append(logp[j])
                e["decision_steps"].append(0)
            for h in range(actions.shape[1]):
                going = [(j, i) for j, i in enumerate(active) if not eps[i]["done"]]
                if not going:
                    break
                results = envs.step([i for _, i in going], [actions[j, h] for j, _ in going])
                for (j, i), (o, r, done, info) in zip(going, results):
                    e = eps[i]
                    e["obs"] = o
                    e["return"] += float(r)
                    e["length"] += 1
                    e["decision_steps"][-1] += 1
                    e["success"] = e["success"] or bool(info.get("success", False))
                    e["done"] = bool(done)
        for e in eps:
            del e["obs"], e["done"]
            out.append(e)
    return out


def evaluate(policy, envs: Envs, init_states, greedy: bool = True) -> float:
    """Greedy success rate over the given initial states."""
    eps = run_episodes(policy, envs, [(int(s), 0) for s in init_states], greedy)
    return float(np.mean([e["success"] for e in eps]))


def evaluate_tasks(policy, config: dict, tasks: list[str], init_states, envs_cache: dict) -> dict:
    """{task: greedy success over ``init_states``}, building each task's envs once into
    ``envs_cache`` (the caller closes them)."""
    out = {}
    for t in tasks:
        if t not in envs_cache:
            envs_cache[t] = make_envs(config, t, len(init_states))
        out[t] = evaluate(policy, envs_cache[t], init_states)
    return out


def collect_demos(config: dict, tasks: list[str], demos_per_task: int, noise: float, seed: int,
                  progress=print) -> dict:
    """Expert rollouts (executed: expert + N(0, noise) on dims 0–5; labelled: the clean expert
    action) from initial states 0..demos_per_task-1 of each task; successful episodes only,
    each step with its episode's index (``episode``: a chunked head's targets stop at it).
    With ``suite.demos``, the first ``demos_per_task`` successful demonstrations of each task
    from those files instead (:mod:`crl.demos`; ``noise`` and ``seed`` do not apply)."""
    path = demos_source(config)
    if path is not None:
        data = demos.load(config, tasks, demos_per_task)
        env = _make_env(config, tasks[0])
        demos.check_proprio(data, env.reset(0, 0)["proprio"].shape[0], path)
        env.close()
        return data
    rng = np.random.default_rng(seed)
    cols = {"rgb": [], "proprio": [], "instruction": [], "tokens": [], "task": [], "episode": []}
    n_ok = 0
    for task in tasks:
        env = _make_env(config, task)
        for i in range(demos_per_task):
            obs = env.reset(seed + i, i)
            ep = {k: [] for k in cols}
            ok = False
            for _ in range(env.horizon):
                a = np.asarray(env.expert_action(), np.float32)
                ep["rgb"].append(obs["rgb"]); ep["proprio"].append(obs["proprio"])
                ep["instruction"].append(obs["instruction"]); ep["tokens"].append(actions_to_tokens(a))
                ep["task"].append(task); ep["episode"].append(n_ok)
                ex = a.copy()
                ex[:6] += rng.normal(0.0, noise, 6).astype(np.float32)
                obs, r, done, info = env.step(np.clip(ex, -1, 1))
                ok = ok or bool(info.get("success"))
                if done:
                    break
            if ok:
                n_ok += 1
                for k in cols:
                    cols[k].extend(ep[k])
        env.close()
    progress(f"[pretrain] demos: {n_ok}/{len(tasks) * demos_per_task} successful, {len(cols['tokens'])} steps")
    return {"rgb": np.stack(cols["rgb"]), "proprio": np.stack(cols["proprio"]).astype(np.float32),
            "instruction": cols["instruction"], "tokens": np.stack(cols["tokens"]).astype(np.int64),
            "task": cols["task"], "episode": np.asarray(cols["episode"], np.int64), "episodes": n_ok}
