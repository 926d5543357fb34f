"""Before/after check of the step-kernel split: every state array bit for bit.

Run once per tree, then compare::

    PYTHONPATH=/tmp/kbase .venv/bin/python docs/results/kernel-split-equivalence/check.py \
        dump /tmp/kernel-before.npz        # the tree before the split (a git worktree)
    .venv/bin/python docs/results/kernel-split-equivalence/check.py dump /tmp/kernel-after.npz
    .venv/bin/python docs/results/kernel-split-equivalence/check.py compare \
        /tmp/kernel-before.npz /tmp/kernel-after.npz

What it steps (seeded, numba backend):

- the simulator: 64 scenes (16 each of S1, S3, S7, S9; test split) for 200 decisions (two
  episodes of 100 decisions, 25 s, on fresh scenes) with random actions and pure-pursuit
  steering along the route plus noise, every output of ``Simulator.step`` saved at every
  decision (new state, reward components, events, terminated / truncated, and the substep
  states of the scenes that were live);
- the same with the scenes' particles (static arrays of batch dimension 1, as the planner
  steps them): 4 scenes x 32 particles for 60 decisions;
- the planner's driving model (``DrivingModel.step``, the compiled transition that calls
  the simulator's kernel) on 3000 varied S3 rows (those of tests/planners/driving/test_kernels.py)
  for each of five model configs, chained for 20 decisions: next states, rewards,
  terminal flags, observation keys and importance ratios.

``compare`` checks every array with ``np.array_equal`` (NaN never occurs in these arrays;
dtypes and shapes must match too) and prints one line per group.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[3]


def _sim_arrays(prefix: str, res, live: np.ndarray, out: dict) -> None:
    st = res.state
    out[f"{prefix}/ego"] = st.ego
    out[f"{prefix}/exo"] = st.exo
    out[f"{prefix}/time_s"] = st.time_s
    out[f"{prefix}/done"] = st.done
    out[f"{prefix}/reward"] = res.reward
    for k, v in res.components.items():
        out[f"{prefix}/comp/{k}"] = v
    for k, v in res.events.items():
        out[f"{prefix}/event/{k}"] = v
    out[f"{prefix}/terminated"] = res.terminated
    out[f"{prefix}/truncated"] = res.truncated
    if res.ego_substeps is not None:  # rows of done scenes are not written by the kernel
        out[f"{prefix}/ego_substeps"] = res.ego_substeps[live]
        out[f"{prefix}/exo_substeps"] = res.exo_substeps[live]


def dump(path: str) -> None:
    import envs
    from envs import Simulator, scene, use_backend
    from envs.control import pure_pursuit
    from envs.scenarios import layout

    print("envs from", envs.__file__)
    print("numpy", np.__version__)
    out: dict[str, np.ndarray] = {}
    sim = Simulator()
    rng = np.random.default_rng(2024)
    fams = ("S1", "S3", "S7", "S9")
    scenes = [scene(f, "test", int(i)) for f in fams for i in rng.integers(0, 1200, 16)]
    max_steer = sim.config.ego.max_steer_rad
    routes = [layout(f).route for f in fams]
    with use_backend("numba"):
        st = sim.reset(scenes)
        for t in range(200):
            if t == 100:  # every episode has ended by its 25 s timeout: 64 fresh scenes
                scenes = [scene(f, "test", int(i)) for f in fams for i in rng.integers(0, 1200, 16)]
                st = sim.reset(scenes)
            b = st.batch_size
            acc = rng.integers(0, 3, b).astype(np.int64)
            # Pure pursuit along each family's route, plus noise: some scenes reach the
            # goal, some leave the road, some crash or time out.
            steer = np.concatenate([
                pure_pursuit(st.ego[16 * i : 16 * (i + 1)], r, sim.config.ego)
                for i, r in enumerate(routes)
            ])  # fmt: skip
            steer = np.clip(steer + rng.normal(0.0, 0.08, b), -max_steer, max_steer)
            live = ~st.done
            res = sim.step(st, acc, steer)
            _sim_arrays(f"sim/{t:03d}", res, live, out)
            st = res.state
            if t % 40 == 39:
                print(f"sim: decision {t + 1}: {int(live.sum())} of {b} scenes live")
        ev = {k: 0 for k in res.events}
        for k in list(out):
            if k.startswith("sim/") and "/event/" in k:
                ev[k.rsplit("/", 1)[1]] += int(out[k].sum())
        print("sim: events over the run", ev)
        for si, sc in enumerate(scenes[::16]):
            st = sim.reset([sc]).particles(32)
            st.ego[:, 0] += rng.uniform(0.0, 60.0, 32)
            for t in range(60):
                acc = rng.integers(0, 3, 32).astype(np.int64)
                steer = np.clip(rng.normal(0.0, 0.05, 32), -max_steer, max_steer)
                live = ~st.done
                res = sim.step(st, acc, steer, validate=False)
                _sim_arrays(f"particles/{si}/{t:03d}", res, live, out)
                st = res.state
    import planners

    print("planners from", planners.__file__)
    sys.path.append(str(ROOT))  # for tests/ (the same file in both trees)
    from tests.planners.test_kernels import _s3_model, _varied_rows

    cfgs = [
        {},
        {"use_proposals": False},
        {"heading_noise_rad": 0.0},
        {"speed_fail_prob": 0.2},
        {"speed_fail_prob": 0.0, "use_proposals": False},
    ]
    with use_backend("numba"):
        for ci, cfg in enumerate(cfgs):
            model = _s3_model(**cfg)
            rng = np.random.default_rng(100 + ci)
            states = _varied_rows(model, rng)
            n = states.shape[0]
            for t in range(20):
                actions = rng.integers(0, 3, n).astype(np.int64)
                uniforms = rng.random((n, model.num_random))
                r = model.step(states, actions, uniforms, t)
                p = f"model/{ci}/{t:02d}"
                out[f"{p}/next_states"] = r.next_states
                out[f"{p}/rewards"] = r.rewards
                out[f"{p}/terminal"] = r.terminal
                out[f"{p}/obs_keys"] = r.obs_keys
                out[f"{p}/importance"] = r.importance
                states = r.next_states
    np.savez_compressed(path, **out)
    print(f"wrote {len(out)} arrays to {path}")


def compare(before: str, after: str) -> int:
    a, b = np.load(before), np.load(after)
    keys_a, keys_b = set(a.files), set(b.files)
    bad = sorted(keys_a ^ keys_b)
    groups: dict[str, list[int]] = {}
    for k in sorted(keys_a & keys_b):
        x, y = a[k], b[k]
        same = x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y)
        g = k.split("/")[0]
        stats = groups.setdefault(g, [0, 0, 0])
        stats[0] += 1
        stats[1] += x.size
        if not same:
            stats[2] += 1
            bad.append(k)
    for g, (n_arr, n_val, n_bad) in groups.items():
        print(f"{g}: {n_arr} arrays, {n_val} values, {n_bad} differ")
    print("missing on one side:", sorted(keys_a ^ keys_b) or "none")
    print("IDENTICAL" if not bad else f"DIFFERENT: {bad[:20]}")
    return 0 if not bad else 1


if __name__ == "__main__":
    if sys.argv[1] == "dump":
        dump(sys.argv[2])
    else:
        sys.exit(compare(sys.argv[2], sys.argv[3]))
