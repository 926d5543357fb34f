"""Evaluation at scale (hyplan.evaluation, ``hyplan evaluate --all / --agents``): same scenes
for every method, parallel workers (processes, Ray), resume without counting twice, the
trial-capped deterministic mode."""

from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path

import pytest

from envs import parse_scene_id, scenes
from hyplan.agents.base import scene_seed
from hyplan.agents.registry import takes_settings
from hyplan.cli import main
from hyplan.evaluation import (
    MAX_TRIALS_BUDGET_S,
    EvalJob,
    EvaluationSettings,
    SettingsMismatchError,
    episode_complete,
    evaluation_jobs,
    interleave_families,
    method_overrides,
    pending_jobs,
    run_evaluation,
)
from hyplan.metrics import metrics_from_run
from hyplan.recording import RunWriter, read_episode, read_run

SCENES = ["S1/test/0360", "S4/test/0100"]


def _scenes():
    return [parse_scene_id(s) for s in SCENES]


def test_jobs_go_scene_by_scene_with_every_method_together():
    jobs = evaluation_jobs(["a", "b"], _scenes(), seed=3)
    assert [(j.method, j.scene_id) for j in jobs] == [
        ("a", SCENES[0]), ("b", SCENES[0]), ("a", SCENES[1]), ("b", SCENES[1])]
    assert jobs[0].filename.endswith(".mcap") and all(j.seed == 3 for j in jobs)


def test_scenes_go_round_robin_over_the_families():
    chosen = scenes(["S1", "S2", "S3"], "test", 2)  # S1 S1 S2 S2 S3 S3
    order = [sc.family for sc in interleave_families(chosen)]
    assert order == ["S1", "S2", "S3", "S1", "S2", "S3"]
    firsts = [sc.scene_id for sc in interleave_families(chosen)[:3]]
    assert firsts == [chosen[0].scene_id, chosen[2].scene_id, chosen[4].scene_id]


def test_scene_seed_depends_on_seed_and_scene_only():
    a, b = _scenes()
    assert scene_seed(0, a) == scene_seed(0, a)
    assert len({scene_seed(0, a), scene_seed(0, b), scene_seed(1, a)}) == 3


def test_resume_runs_only_missing_aborted_and_truncated_episodes(tmp_path):
    settings = EvaluationSettings(("reactive", "oracle"), seed=0)
    first = run_evaluation(tmp_path, _scenes(), settings)
    assert len(first) == 4
    files = {p.name: p for p in tmp_path.glob("*.mcap")}
    assert len(files) == 4 and all(episode_complete(p) for p in files.values())
    jobs = evaluation_jobs(settings.methods, _scenes(), 0)
    assert pending_jobs(tmp_path, jobs) == []

    # one file lost, one truncated (a killed writer), one aborted (an interrupted episode)
    lost, cut, aborted = (tmp_path / j.filename for j in jobs[:3])
    lost.unlink()
    data = cut.read_bytes()
    cut.write_bytes(data[: len(data) // 20])  # the steps and the summary gone
    run = RunWriter.attach(tmp_path)
    meta = {"method": jobs[2].method, "scene_id": jobs[2].scene_id, "scenario": "S4",
            "split": "test", "seed": 0}
    # an interrupted rerun of a finished episode keeps the finished file ...
    run.episode(meta, overwrite=True).abort("run interrupted")
    assert episode_complete(aborted)
    # ... and an interrupted episode with no earlier file leaves one marked aborted
    aborted.unlink()
    run.episode(meta).abort("run interrupted")
    assert aborted.is_file() and not episode_complete(aborted)
    assert pending_jobs(tmp_path, jobs) == jobs[:3]

    again = run_evaluation(tmp_path, _scenes(), settings)
    assert sorted((r.method, r.scene_id) for r in again) == sorted(
        (j.method, j.scene_id) for j in jobs[:3])
    report = metrics_from_run(tmp_path)
    # every (method, scene) once: 2 methods x 2 scenes, nothing counted twice
    assert [m.n_episodes for m in report.methods] == [2, 2] and not report.problems
    run = read_run(tmp_path)
    assert sorted((e.meta["method"], e.meta["scene_id"]) for e in run.episodes) == sorted(
        (j.method, j.scene_id) for j in jobs)
    # the deterministic reactive rule: the rerun episode equals the first one
    by = {(r.method, r.scene_id): r for r in first}
    for r in again:
        assert r.steps == by[(r.method, r.scene_id)].steps
        assert r.crash == by[(r.method, r.scene_id)].crash
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["methods"] == ["reactive", "oracle"]
    assert manifest["evaluation"]["methods"] == {"reactive": {}, "oracle": {}}


def test_resume_with_other_settings_is_refused_naming_the_field(tmp_path):
    run_evaluation(tmp_path, _scenes()[:1], EvaluationSettings(("reactive",), seed=0))
    with pytest.raises(SettingsMismatchError, match="seed: recorded 0, asked 1"):
        run_evaluation(tmp_path, _scenes()[:1], EvaluationSettings(("reactive",), seed=1))
    run_evaluation(tmp_path, _scenes()[:1], EvaluationSettings(("isdespotp",), max_trials=2))
    before = sorted(p.name for p in tmp_path.iterdir())
    with pytest.raises(SettingsMismatchError, match="isdespotp options"):
        run_evaluation(tmp_path, _scenes()[:1],
                       EvaluationSettings(("isdespotp",), max_trials=3))
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written
    # a new method joins; the trial cap does not touch the reactive rule
    run_evaluation(tmp_path, _scenes()[:1], EvaluationSettings(("oracle",), max_trials=3))
    rec = json.loads((tmp_path / "manifest.json").read_text())["evaluation"]
    assert rec["methods"]["isdespotp"]["search.max_trials"] == "2"
    assert set(rec["methods"]) == {"reactive", "isdespotp", "oracle"}


def test_more_local_workers_than_cores_or_an_unknown_backend_is_refused(tmp_path):
    s = EvaluationSettings(("reactive",))
    with pytest.raises(ValueError, match="one process per core"):
        run_evaluation(tmp_path, _scenes(), s, workers=(os.cpu_count() or 1) + 1)
    with pytest.raises(ValueError, match="unknown backend 'mpi'"):
        run_evaluation(tmp_path, _scenes(), s, backend="mpi")
    assert not (tmp_path / "manifest.json").exists()


def test_trial_cap_goes_to_the_planners_only_and_bounds_their_trials(tmp_path):
    s = EvaluationSettings(("isdespotp", "reactive"), max_trials=2)
    planner = takes_settings("isdespotp")
    assert planner and not takes_settings("reactive")
    assert method_overrides("isdespotp", s, planner) == {
        "search.max_trials": "2", "search.time_budget_s": str(MAX_TRIALS_BUDGET_S)}
    per = EvaluationSettings(("isdespotp",), max_trials=2, method_trials={"isdespotp": 50})
    assert method_overrides("isdespotp", per, planner)["search.max_trials"] == "50"
    assert method_overrides("reactive", s, False) == {}
    sc = parse_scene_id("S4/test/0100")
    (r,) = run_evaluation(tmp_path, [sc], EvaluationSettings(("isdespotp",), max_trials=2))
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["agent_configs"]["isdespotp"]["search"]["max_trials"] == 2
    ep = read_episode(tmp_path / EvalJob("isdespotp", sc.scene_id, 0).filename)
    ptn = ep.steps.planner["PTN"][ep.steps.has_planner]
    assert len(ptn) > 0 and float(ptn.max()) <= 2.0
    assert 0.0 < r.effort["PTN"] <= 2.0


def _outcomes(results):
    return sorted((r.method, r.scene_id, r.steps, r.crash, r.goal, round(r.ret, 9))
                  for r in results)


def test_two_local_processes_give_the_sequential_results(tmp_path):
    s = EvaluationSettings(("reactive", "nava2c"), seed=0)
    seq = run_evaluation(tmp_path / "seq", _scenes(), s)
    par = run_evaluation(tmp_path / "par", _scenes(), s, workers=2)
    assert _outcomes(par) == _outcomes(seq)
    assert len(list((tmp_path / "par").glob("*.mcap"))) == 4


def _recorded(run_dir: Path) -> dict:
    """Per (method, scene): every step's action, ego pose, pi and planner tree."""
    out = {}
    for path in sorted(run_dir.glob("*.mcap")):
        ep = read_episode(path)
        st = ep.steps
        out[(ep.method, ep.scene_id)] = (
            st.acc, st.ego["x"], st.ego["y"], st.pi, [ep.tree(i) for i in ep.tree_indices])
    return out


def _assert_same_episodes(a: dict, b: dict) -> None:
    import numpy as np

    assert a.keys() == b.keys()
    for key in a:
        *cols_a, trees_a = a[key]
        *cols_b, trees_b = b[key]
        for x, y in zip(cols_a, cols_b, strict=True):
            np.testing.assert_array_equal(x, y, err_msg=str(key))
        assert len(trees_a) == len(trees_b) == len(cols_a[0]) > 0
        for ta, tb in zip(trees_a, trees_b, strict=True):
            assert ta.keys() == tb.keys()
            for f in ta:
                np.testing.assert_array_equal(ta[f], tb[f], err_msg=f"{key} {f}")


@pytest.mark.slow
def test_hyplan_with_a_trial_cap_is_the_same_sequential_parallel_and_resumed(tmp_path):
    """HyPlan (full, MC dropout, pruning) with --max-trials 2: one worker, two workers and a
    resumed run (the second scene's episode lost, so it runs first in a fresh agent) record
    identical episodes and trees (every node's bounds, phi, mu~, sd~), whatever ran before
    an episode in the process: its masks come from its own generator, seeded per episode."""
    import shutil

    import numpy as np
    import torch

    s = EvaluationSettings(("hyplan",), seed=0, max_trials=2)
    torch.manual_seed(1)  # the global RNG differs between the runs: it plays no part
    seq = run_evaluation(tmp_path / "seq", _scenes(), s)
    torch.manual_seed(2)
    par = run_evaluation(tmp_path / "par", _scenes(), s, workers=2)
    shutil.copytree(tmp_path / "seq", tmp_path / "resumed")
    second = evaluation_jobs(s.methods, _scenes(), s.seed)[-1]
    (tmp_path / "resumed" / second.filename).unlink()
    torch.manual_seed(3)
    again = run_evaluation(tmp_path / "resumed", _scenes(), s)
    assert [r.scene_id for r in again] == [second.scene_id]
    assert _outcomes(par) == _outcomes(seq)
    want = _recorded(tmp_path / "seq")
    _assert_same_episodes(_recorded(tmp_path / "par"), want)
    _assert_same_episodes(_recorded(tmp_path / "resumed"), want)
    phi = np.concatenate([t["phi"] for *_, trees in want.values() for t in trees])
    assert np.nanmax(phi) > 0  # the confidence was in play


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="needs hyplan[ray]")
def test_ray_backend_on_a_local_instance_gives_the_same_results(tmp_path):
    import ray

    s = EvaluationSettings(("reactive",), seed=0)
    seq = run_evaluation(tmp_path / "seq", _scenes(), s)
    try:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
                 runtime_env={"env_vars": {"PYTHONPATH": str(Path(__file__).parents[2])}})
        par = run_evaluation(tmp_path / "ray", _scenes(), s, workers=2, backend="ray")
    finally:
        ray.shutdown()
    assert _outcomes(par) == _outcomes(seq)


def test_cli_evaluate_agents_records_resumes_and_reports(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["evaluate", "--agents", "reactive,oracle", "--scenario", "S1", "--limit", "2",
            "--out", str(out)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "Table I" in text and "oracle" in text and "4 episodes run" in text
    assert main(argv) == 0
    captured = capsys.readouterr()
    assert "4 of 4 episodes already recorded" in captured.err
    assert "0 episodes run" in captured.out
    ids = {sc.scene_id for sc in scenes(["S1"], "test", 2)}
    assert {read_episode(p).meta["scene_id"] for p in out.glob("*.mcap")} == ids
    # other settings into the same folder: refused with the reason, exit status 2
    assert main([*argv, "--seed", "5"]) == 2
    assert "seed: recorded 0, asked 5" in capsys.readouterr().err
    assert main([*argv, "--max-trials", "navppo=3"]) == 2
    assert ("--max-trials navppo=3: 'navppo' is not among the methods run (allowed: "
            "reactive, oracle)") in capsys.readouterr().err
    assert main([*argv, "--max-trials", "x=0"]) == 2
    assert "expected N or METHOD=N" in capsys.readouterr().err


def test_cli_evaluate_all_names_every_registered_agent(monkeypatch):
    import hyplan.cli as cli
    from hyplan.agents import agent_names

    seen = {}

    def fake(args, methods):
        seen["methods"] = methods
        return 0

    monkeypatch.setattr(cli, "cmd_evaluate_many", fake)
    assert main(["evaluate", "--all", "--limit", "1"]) == 0
    assert seen["methods"] == agent_names()


BUILDS: list[str] = []


def _counted_reactive(sim):
    """The reactive agent under another name, counting how often it is built."""
    from hyplan.agents.reactive import ReactiveAgent

    BUILDS.append("counted")
    agent = ReactiveAgent(sim)
    agent.name = "counted"
    return agent


def test_an_evaluation_in_this_process_builds_each_agent_once(tmp_path, monkeypatch):
    from hyplan.agents import registry

    monkeypatch.setitem(registry.AGENTS, "counted", f"{__name__}:_counted_reactive")
    BUILDS.clear()
    out = run_evaluation(tmp_path, _scenes(), EvaluationSettings(("counted", "oracle")))
    assert len(out) == 4 and BUILDS == ["counted"]
    BUILDS.clear()
    assert main(["evaluate", "--agent", "counted", "--scene", SCENES[0], "--no-record"]) == 0
    assert BUILDS == ["counted"]


def test_an_installed_package_adds_an_agent_by_entry_point(tmp_path, monkeypatch, capsys):
    """A package's ``[project.entry-points."hyplan.agents"]`` entry is an agent of every
    command (here the counting reactive agent above, as an installed package would add it)."""
    import importlib.metadata as md

    from hyplan.agents import registry

    real = md.entry_points

    def entry_points(**kw):
        if kw.get("group") == registry.ENTRY_POINT_GROUP:
            return md.EntryPoints([md.EntryPoint(
                "counted", f"{__name__}:_counted_reactive", registry.ENTRY_POINT_GROUP)])
        return real(**kw)

    monkeypatch.setattr(md, "entry_points", entry_points)
    assert registry.agent_names()[-1] == "counted" and "counted" not in registry.AGENTS
    BUILDS.clear()
    out = tmp_path / "run"
    assert main(["evaluate", "--agent", "counted", "--scene", SCENES[0], "--out", str(out)]) == 0
    assert BUILDS == ["counted"] and len(list(out.glob("counted__*.mcap"))) == 1
    assert main(["evaluate", "--agent", "countd", "--scene", SCENES[0], "--no-record"]) == 2
    assert "allowed: hyplan," in capsys.readouterr().err
