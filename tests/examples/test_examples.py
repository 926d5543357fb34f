"""The examples under ``examples/`` run, at a small size, and do what they say.

Each example is loaded from its file as a user runs it (``examples/`` is not a package);
the PPO example runs as a subprocess, as ``python examples/train_ppo.py``, so that its
registration of an agent from outside the package and its ``hyplan evaluate`` run in a
process of their own (the command sets torch's thread count for its process).
"""

from __future__ import annotations

import importlib.util
import math
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "examples"


def load(name: str) -> ModuleType:
    """``examples/<name>.py`` as a module (registered, so dataclasses and pickling work)."""
    spec = importlib.util.spec_from_file_location(f"hyplan_example_{name}", EXAMPLES / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


# --- RockSample with the generic IS-DESPOT* search ------------------------------------------

def test_rocksample_model_steps_by_the_rules() -> None:
    rs = load("rocksample")
    good_0 = 1  # rock 0 good, the others bad
    at_rock_0 = np.array([[*rs.ROCKS[0], good_0]] * 3)
    out = rs.RockSample().step(at_rock_0, np.array([rs.SAMPLE, rs.EAST, rs.CHECK + 0]),
                               np.array([[0.0], [0.0], [0.0]]), depth=0)
    assert out.rewards.tolist() == [10.0, 10.0, 0.0]  # sample good; leave east from x = 3
    assert out.terminal.tolist() == [False, True, False]
    assert out.next_states[0, 2] == 0  # a sampled rock is bad afterwards
    assert out.obs_keys[2] == rs.OBS_GOOD  # a check at distance 0 is always right
    wall = rs.RockSample().step(np.array([[0, 0, 0]]), np.array([rs.WEST]), np.zeros((1, 1)), 0)
    assert wall.rewards[0] == -100.0 and wall.next_states[0, :2].tolist() == [0, 0]


def test_rocksample_search_brackets_the_value_and_drives_an_episode() -> None:
    rs = load("rocksample")
    config = rs.DespotConfig(num_scenarios=32, max_depth=30, discount=rs.GAMMA,
                             time_budget_s=60.0, max_trials=20, target_gap=0.01)
    model = rs.RockSample()
    result = rs.search(model, rs.lower_bound, rs.upper_bound, config, np.random.default_rng(0))
    leave_now = 10.0 * rs.GAMMA ** (rs.SIZE - rs.START[0] - 1)
    # The lower bound is the value of leaving at once, so the root can only do better; the
    # upper bound at the root (every rock good and at its distance) caps the root's.
    assert result.root_lower >= leave_now - 1e-9
    assert result.root_lower <= result.root_upper
    assert result.action != rs.WEST  # never into the wall
    ret, actions = rs.run_episode(config, seed=1)
    assert actions[-1] == "east" and ret > 0
    # Deterministic: a trial cap and a budget that does not bind.
    assert rs.run_episode(config, seed=1) == (ret, actions)


def test_rocksample_belief_update_is_bayes() -> None:
    rs = load("rocksample")
    model = rs.RockSample()
    model.position = np.array(rs.ROCKS[1])
    rs.update_belief(model, rs.CHECK + 1, rs.OBS_GOOD)  # distance 0: a sure report
    good_1 = (rs.ALL_ROCK_SETS >> 1) & 1 == 1
    assert model.belief[~good_1].sum() == pytest.approx(0.0)
    rs.update_belief(model, rs.SAMPLE, rs.OBS_NONE)  # sampled: rock 1 is bad now
    assert model.belief[good_1].sum() == pytest.approx(0.0)
    assert model.belief.sum() == pytest.approx(1.0)


# --- reading MCAP files with the plain mcap reader ------------------------------------------

def test_read_mcap_recomputes_crash_rate_and_ttg_as_hyplan_metrics(tmp_path, capsys) -> None:
    from envs import Simulator, parse_scene_id
    from hyplan.agents import make_agent, run_scenes
    from hyplan.metrics import metrics_from_run

    sim = Simulator()
    scenes = [parse_scene_id(s) for s in ("S1/test/0100", "S1/test/0900", "S3/test/0853",
                                          "S3/test/0047")]  # fmt: skip
    run_scenes(scenes, make_agent("reactive", sim), sim, tmp_path / "run")
    example = load("read_mcap")
    rows = example.recompute(tmp_path / "run")
    report = metrics_from_run(tmp_path / "run")
    assert {k[1] for k in rows} == {"S1", "S3"}
    for (method, scenario), row in rows.items():
        ref = report.scenario(method, scenario)
        assert row["episodes"] == ref.n_episodes == 2
        assert row["crash_pct"] == pytest.approx(ref.crash_pct)
        if row["ttg_s"] is None:
            assert math.isnan(ref.ttg_s)
        else:
            assert row["ttg_s"] == pytest.approx(ref.ttg_s)
    assert example.main([str(tmp_path / "run")]) == 0
    assert "crash %" in capsys.readouterr().out


# --- PPO on CTS2Env, evaluated with `hyplan evaluate` -----------------------------------------

@pytest.mark.slow  # a fresh process imports torch and TorchRL: 10-20 s on two cores
def test_train_ppo_trains_registers_and_evaluates(tmp_path) -> None:
    out = tmp_path / "my_ppo"
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / "train_ppo.py"), "--out", str(out), "--iterations", "2",
         "--num-scenes", "4", "--rollout-len", "16", "--eval-scenario", "S4",
         "--eval-limit", "1"],
        cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "iteration 2/2" in proc.stdout
    assert (out / "policy.pt").is_file()
    files = sorted(p.name for p in (out / "eval").glob("*.mcap"))
    assert len(files) == 1 and files[0].startswith("my_ppo__S4-test-"), files
    assert "recorded to" in proc.stdout
    # A quiet start: the example's and the command's output hold no warning.
    assert "Warning" not in proc.stderr, proc.stderr[-3000:]
