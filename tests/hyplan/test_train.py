"""The training recipe (paper Alg. 3): runs, checkpoints, logs, exact resume, HyPlan policy."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from envs.scenarios import scenes
from envs.torchrl_env import CTS2Env
from hyplan.checkpoint import CheckpointMismatchError, load_checkpoint
from hyplan.keys import PLANNER_STATS
from hyplan.learning import (
    CHECKPOINT_NAME,
    LOG_NAME,
    PLOT_NAME,
    RunExistsError,
    TrainConfig,
    checkpoint_kind,
    export_checkpoint,
    train,
)
from hyplan.models.navppo import NavPPOConfig, make_navppo
from hyplan.perception import family_of

torch.set_num_threads(1)
# Short episodes: S1 scenes end at the goal in about 50 decisions.
FAST = {"families": ("S1",), "checkpoint_every": 1}
TINY_PLANNER = {"num_scenarios": 16, "max_trials": 2, "time_budget_s": 30.0, "max_depth": 5}


def _cfg(tmp: Path, method: str, episodes: int, **kw) -> TrainConfig:
    extra = TINY_PLANNER if method == "hyplan" else {}
    return TrainConfig(method=method, episodes=episodes, out_dir=str(tmp), **FAST, **extra, **kw)


@pytest.mark.parametrize("method", ["navppo", "nava2c", "hyplan"])
def test_two_episodes_write_checkpoint_log_and_plot(tmp_path: Path, method: str) -> None:
    res = train(_cfg(tmp_path, method, 2))
    assert res.counters["episodes"] == 2 and res.counters["updates"] == 2
    assert res.counters["frames"] == sum(e.length for e in res.episodes) > 0
    rows = [json.loads(x) for x in (tmp_path / LOG_NAME).read_text().splitlines()]
    assert [r["episode"] for r in rows] == [1, 2]
    assert all(np.isfinite(r["ret"]) and r["losses"] for r in rows)
    ckpt = load_checkpoint(tmp_path / CHECKPOINT_NAME, config=NavPPOConfig(),
                           kind=checkpoint_kind(method))  # fmt: skip
    assert ckpt.counters["episodes"] == 2 and ckpt.optimizer is not None
    assert (tmp_path / PLOT_NAME).stat().st_size > 1000
    shipped = export_checkpoint(tmp_path / CHECKPOINT_NAME, tmp_path / "ship" / f"{method}.pt")
    assert shipped.stat().st_size < 5 * 2**20  # no optimizer state
    from hyplan.agents.learners import load_network

    net = load_network(method, shipped)
    for k, v in net.state_dict().items():
        assert torch.equal(v, ckpt.model[k])
    if method == "hyplan":
        assert "loss_critic" in rows[0]["losses"] and "kl_planner" in rows[0]["losses"]
        assert {"pt_ms", "ptn", "bnn", "nnet_ms"} <= set(rows[0]["planner"])
        assert rows[0]["planner"]["ptn"] <= TINY_PLANNER["max_trials"]


def test_resume_continues_exactly(tmp_path: Path) -> None:
    straight = train(_cfg(tmp_path / "a", "navppo", 3))
    train(_cfg(tmp_path / "b", "navppo", 2))
    resumed = train(_cfg(tmp_path / "b", "navppo", 3), resume=True)
    a = load_checkpoint(tmp_path / "a" / CHECKPOINT_NAME)
    b = load_checkpoint(tmp_path / "b" / CHECKPOINT_NAME)
    for k in ("episodes", "frames", "updates"):
        assert a.counters[k] == b.counters[k]
    assert [e.scene_id for e in resumed.episodes] == [straight.episodes[2].scene_id]
    assert resumed.episodes[0].ret == straight.episodes[2].ret
    for k, v in a.model.items():
        assert torch.equal(v, b.model[k]), k  # bit-exact weights after the third update
    log = (tmp_path / "b" / LOG_NAME).read_text().splitlines()
    assert len(log) == 3  # the resumed run appends to the log


def test_resume_with_another_config_fails(tmp_path: Path) -> None:
    train(_cfg(tmp_path, "navppo", 1))
    with pytest.raises(CheckpointMismatchError, match="lr"):
        train(_cfg(tmp_path, "navppo", 2, lr=1e-3), resume=True)
    with pytest.raises(CheckpointMismatchError, match="kind"):
        train(_cfg(tmp_path, "nava2c", 2), resume=True)
    bigger = dataclasses.replace(_cfg(tmp_path, "navppo", 2), net=NavPPOConfig(lstm_hidden=64))
    with pytest.raises(CheckpointMismatchError, match="lstm_hidden"):
        train(bigger, resume=True)


def _first_observation() -> tuple[Any, dict]:
    from hyplan.agents import AgentObservation

    env = CTS2Env(scene_pool=scenes(["S1"], "train")[:1])
    td = env.reset()
    for _ in range(4):  # a few steps so that the ego moves and the tree branches
        td.set("acc", torch.tensor(2))
        td.set("steer", torch.zeros(1))
        td = env.step(td)["next"]
    obs = AgentObservation(
        family_of(int(td["layout_id"])), td["ego"].double().numpy(), td["exo_pos"].double().numpy(),
        td["exo_visible"].numpy(), td["exo_hist"].double().numpy(),
        td["exo_hist_visible"].numpy(), float(td["time_s"]),
        prev_reward=float(td["prev_reward"]), prev_acc=int(td["prev_acc"]),
    )  # fmt: skip
    return obs, {"prev_reward": float(td["prev_reward"]), "prev_acc": int(td["prev_acc"])}


def _decide(agent, obs, net):
    """One decision from the episode's first LSTM state."""
    h, c = net.initial_state(1)
    return agent.act(dataclasses.replace(obs, recurrent=(h[0], c[0])))


def test_planner_pi_and_one_critic_call_per_expansion() -> None:
    from hyplan.agents.hyplan import HyPlanAgent, HyPlanConfig

    torch.manual_seed(0)
    net = make_navppo().net
    with torch.no_grad():
        net.critic_head.module.linear.bias.fill_(2.0)  # optimistic: U > L_tr, trials go deep
    cfg = HyPlanConfig.for_training(num_scenarios=16, max_trials=6, time_budget_s=30.0)
    planner = HyPlanAgent(net, cfg)
    planner.reset(None, 0)
    calls = {"n": 0, "nodes": 0}
    inner = net.evaluate_nodes_with_state

    def counting(images, x_in, hidden, passes=None):
        calls["n"] += 1
        calls["nodes"] += images.shape[0]
        return inner(images, x_in, hidden, passes)

    net.evaluate_nodes_with_state = counting  # type: ignore[method-assign]
    obs, _ = _first_observation()
    dec = _decide(planner, obs, net)
    st = dec.info["stats"]
    assert st["num_expansions"] >= 2
    assert calls["n"] == st["num_bound_calls"] == st["num_expansions"] + 1  # + the root
    assert calls["nodes"] == st["bnn"]  # every node exactly once
    assert dec.pi.shape == (3,) and (dec.pi > 0).all() and dec.pi.sum() == pytest.approx(1.0)
    assert dec.value is not None and planner.hidden[0].shape == (128,)
    assert set(PLANNER_STATS) <= set(dec.planner.stats)  # Table II names, plus pi_entropy


def test_upper_bound_is_never_below_ltr() -> None:
    from hyplan.agents.critic import NodeCritic
    from hyplan.agents.hyplan import HyPlanAgent, HyPlanConfig

    torch.manual_seed(0)
    net = make_navppo().net
    with torch.no_grad():
        net.critic_head.module.linear.bias.fill_(-1e3)  # a pessimistic critic
    cfg = HyPlanConfig.for_training(num_scenarios=16, max_trials=4, time_budget_s=30.0)
    planner = HyPlanAgent(net, cfg)
    planner.reset(None, 0)
    seen: list[tuple[np.ndarray, np.ndarray]] = []
    critic: NodeCritic = planner.critic
    upper = critic.upper

    def spy(query):
        u = upper(query)
        seen.append((u, critic._cache_ltr.copy()))
        return u

    critic.upper = spy  # type: ignore[method-assign]
    obs, _ = _first_observation()
    dec = _decide(planner, obs, net)
    assert seen  # (backups may still clip: L_tr of a parent is not a true lower bound)
    for u, ltr in seen:
        np.testing.assert_array_equal(u, ltr)  # V = -1000 < L_tr everywhere: U = L_tr
    assert dec.value < -900


def test_confidence_hook_blends_the_lower_bound() -> None:
    from hyplan.agents.hyplan import HyPlanAgent, HyPlanConfig

    torch.manual_seed(0)
    net = make_navppo().net
    cfg = HyPlanConfig.for_training(num_scenarios=16, max_trials=3, time_budget_s=30.0)
    lowers: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    planner = HyPlanAgent(net, cfg, confidence=lambda mean, var: np.full(mean.shape, 0.5))
    lower = planner.critic.lower

    def spy(query):
        out = lower(query)
        lowers.append((out, planner.critic._cache_ltr.copy(), planner.critic._cache_upper))
        return out

    planner.critic.lower = spy  # type: ignore[method-assign]
    planner.reset(None, 0)
    obs, _ = _first_observation()
    _decide(planner, obs, net)
    assert lowers
    for out, ltr, up in lowers:
        np.testing.assert_allclose(out, 0.5 * ltr + 0.5 * up)


def test_training_episodes_are_recorded_to_mcap(tmp_path) -> None:
    from hyplan.recording import iter_run

    cfg = TrainConfig(method="navppo", episodes=2, out_dir=str(tmp_path / "run"), seed=3,
                      families=("S9",))  # fmt: skip
    result = train(cfg)
    problems: list = []
    eps = list(iter_run(tmp_path / "run" / "episodes", problems))
    assert not problems and len(eps) == 2
    for ep in eps:
        assert ep.meta["method"] == "navppo-train"
        assert ep.summary["steps"] == len(ep.steps) > 0
        assert len(ep.image_indices) == len(ep.steps)
    assert {e.scene_id for e in eps} == {log.scene_id for log in result.episodes}
    assert sum(e.summary["steps"] for e in eps) == result.counters["frames"]


def test_train_flags_reach_the_baseline_losses() -> None:
    import argparse

    from hyplan.learning.cli import add_train_arguments, config_from_args
    from hyplan.learning.factories import make_loss

    p = argparse.ArgumentParser()
    add_train_arguments(p)
    cfg = config_from_args(p.parse_args(["--normalize-advantage", "--entropy-coef", "0.03"]))
    assert cfg.normalize_advantage and cfg.entropy_coef == 0.03
    loss = make_loss(cfg, make_navppo(cfg.net))
    assert loss.normalize_advantage is True
    assert float(loss.entropy_coeff) == pytest.approx(0.03)
    default = make_loss(config_from_args(p.parse_args([])), make_navppo(cfg.net))
    assert default.normalize_advantage is False
    assert float(default.entropy_coeff) == pytest.approx(0.01)


# --------------------------------------------------------------------------- the CLI


def _parser():
    import argparse

    from hyplan.learning.cli import add_train_arguments

    p = argparse.ArgumentParser(prog="hyplan train")
    add_train_arguments(p)
    return p


def _leaf_fields(cls: type, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    import typing

    hints = typing.get_type_hints(cls)
    out: list[tuple[str, ...]] = []
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            out += _leaf_fields(hint, (*prefix, f.name))
        else:
            out.append((*prefix, f.name))
    return out


def test_every_config_field_has_a_documented_cli_option() -> None:
    from hyplan.learning.cli import config_options

    options = {opt.path: opt for opt in config_options(TrainConfig)}
    fields = _leaf_fields(TrainConfig)
    assert set(options) == set(fields) and ("net", "lstm_hidden") in options
    p = _parser()
    known = {s for a in p._actions for s in a.option_strings}
    for path in fields:
        opt = options[path]
        assert "--" + "-".join(path).replace("_", "-") in known, path
        assert not opt.kwargs["help"].startswith(" (default"), f"{path} has no help text"
    cfg = _cli_config(["--max-depth", "7", "--max-grad-norm", "0.3"])
    assert cfg.max_depth == 7 and cfg.max_grad_norm == 0.3
    assert cfg == dataclasses.replace(TrainConfig(), max_depth=7, max_grad_norm=0.3)
    assert _cli_config([]) == TrainConfig()


def _cli_config(argv: list[str]) -> TrainConfig:
    from hyplan.learning.cli import config_from_args

    return config_from_args(_parser().parse_args(argv))


def test_cli_types_and_the_documented_flags() -> None:
    cfg = _cli_config([
        "--method", "hyplan", "--episodes", "3", "--out", "runs/x", "--entropy-coef", "0.02",
        "--normalize-advantage", "--backend", "process", "--num-collectors", "2",
        "--time-budget", "0.1", "--max-trials", "4", "--max-wall-s", "9.5", "--families",
        "S1", "S3", "--no-record", "--net-lstm-hidden", "64", "--net-conv-channels", "8", "8",
        "8", "--threads", "2",
    ])  # fmt: skip
    assert (cfg.method, cfg.episodes, cfg.out_dir) == ("hyplan", 3, "runs/x")
    assert cfg.backend == "process"
    assert cfg.entropy_coef == 0.02 and cfg.normalize_advantage and not cfg.record
    assert (cfg.time_budget_s, cfg.max_trials, cfg.max_wall_s) == (0.1, 4, 9.5)
    assert cfg.families == ("S1", "S3") and cfg.threads == 2
    assert cfg.net == NavPPOConfig(lstm_hidden=64, conv_channels=(8, 8, 8))
    assert _cli_config(["--num-collectors", "2"]).backend == "process"  # workers: processes
    assert _cli_config(["--max-trials", "none", "--families"]) == TrainConfig()
    with pytest.raises(SystemExit):
        _parser().parse_args(["--method", "ppo"])  # choices from the Literal
    with pytest.raises(SystemExit):
        _parser().parse_args(["--resume", "--overwrite"])


def test_field_docs_reads_the_attributes_section() -> None:
    from hyplan.learning.cli import field_docs

    @dataclasses.dataclass(frozen=True)
    class Demo:
        """Title.

        Attributes:
            a: the first,
                continued.
            b, c: two at once.

        Notes:
            d: not a field entry.
        """

        a: int = 1
        b: int = 2
        c: int = 3

    assert field_docs(Demo) == {"a": "the first, continued.", "b": "two at once.",
                                "c": "two at once."}  # fmt: skip


def _snapshot(folder: Path) -> dict[str, tuple[bytes, int]]:
    return {str(p.relative_to(folder)): (p.read_bytes(), p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file()}  # fmt: skip


def test_cli_refuses_to_overwrite_a_run_and_overwrites_when_asked(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from hyplan.learning.cli import cmd_train

    run = tmp_path / "run"
    (run / "episodes").mkdir(parents=True)
    (run / CHECKPOINT_NAME).write_bytes(b"an earlier run's weights")
    (run / LOG_NAME).write_text('{"episode": 1}\n')
    (run / "episodes" / "old.mcap").write_bytes(b"x")
    before = _snapshot(run)
    argv = ["--method", "navppo", "--episodes", "1", "--families", "S1", "--out", str(run)]
    assert cmd_train(_parser().parse_args(argv)) != 0
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--resume" in err and "--overwrite" in err
    assert str(run) in err and _snapshot(run) == before  # nothing in the folder changed
    with pytest.raises(RunExistsError):
        train(_cfg(run, "navppo", 1))
    assert _snapshot(run) == before

    assert cmd_train(_parser().parse_args([*argv, "--overwrite", "--no-record"])) == 0
    rows = (run / LOG_NAME).read_text().splitlines()
    assert len(rows) == 1 and json.loads(rows[0])["episode"] == 1
    assert load_checkpoint(run / CHECKPOINT_NAME).counters["episodes"] == 1
    assert not (run / "episodes").exists()  # the earlier run's episodes went with it


def test_cli_resume_without_a_checkpoint_fails_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from hyplan.learning.cli import cmd_train

    assert cmd_train(_parser().parse_args(["--out", str(tmp_path / "none"), "--resume"])) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no checkpoint" in err
    assert not (tmp_path / "none").exists()


def test_collecting_processes_run_the_configured_torch_threads(tmp_path: Path) -> None:
    from hyplan.learning.factories import _EnvMaker, torch_threads

    before = torch.get_num_threads()
    with torch_threads(2):
        assert torch.get_num_threads() == 2
        _EnvMaker(NavPPOConfig(), scenes(["S1"], "train")[:1], 0, threads=1)()
        assert torch.get_num_threads() == 1  # what a worker process runs with
    assert torch.get_num_threads() == before
    seen: list[int] = []
    with torch_threads(2):  # direct: collects in this process, with cfg.threads
        train(
            _cfg(tmp_path, "navppo", 1, record=False),
            lambda _: seen.append(torch.get_num_threads()),
        )
        assert torch.get_num_threads() == 2  # and gives the caller its count back
    assert seen == [1]
    assert TrainConfig().threads == 1
