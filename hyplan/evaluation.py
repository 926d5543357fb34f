"""Evaluation at scale: many methods on the same scenes, in parallel, resumable.

``hyplan evaluate --all`` (or ``--agents a,b,...``) runs every named method on one list of
scenes and records one MCAP file per (method, scene, seed) into one run folder, so that
``hyplan metrics RUN_DIR`` makes Tables I and II from the files alone.

* **The same scenes for every method.** The jobs are ordered scene by scene, each scene's
  methods together, the scenes round-robin over the families, so an evaluation stopped
  half-way has every method on (nearly) the same scenes of every family; ``hyplan report``
  keeps exactly the common ones.
* **Parallel.** ``workers`` local processes (``spawn``ed, each with ``threads`` torch threads,
  one by default) or, with ``backend="ray"``, Ray tasks on a local or running Ray cluster
  (``ray.init(address=...)`` before the call, or ``RAY_ADDRESS``). Wall-clock planning budgets
  shrink under load, so no more local processes than cores are allowed.
* **Resumable.** An episode counts once its file is complete (it has its summary); a
  stopped evaluation started again with the same folder runs only the missing or
  incomplete episodes (an interrupted episode leaves a file marked aborted, which is run
  again and replaced), so nothing is counted twice. The manifest keeps the evaluation's
  settings; resuming with other settings (trial cap, ``--set`` options, seed, split) is
  refused, naming the difference; new methods may join the folder later.
* **Deterministic mode.** ``max_trials`` (and per method ``method_trials``) caps every
  IS-DESPOT* planner's trials per decision and lifts its wall-clock budget to
  :data:`MAX_TRIALS_BUDGET_S`, so the planners' decisions no longer depend on the
  machine's load; their speed is then measured separately (``hyplan bench``) on an idle
  machine.

The parent process builds every agent once (a missing checkpoint fails before any episode
runs) and writes the manifest; run in this process (one worker), the episodes use those
agents; worker processes build their own, once each, and only write episode files.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import signal
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from envs import parse_scene_id
from envs.scenarios import Scene
from envs.sim import Simulator
from hyplan.agents.base import Agent, EpisodeOutcome
from hyplan.agents.loop import RUN_WRITER_OPTIONS, open_run, record_episode, warm_up
from hyplan.agents.overrides import OverrideError
from hyplan.agents.registry import make_agent, takes_settings
from hyplan.recording import RunWriter, episode_filename, load_manifest, read_episode, run_lock
from hyplan.recording.reader import RecordingError

__all__ = [
    "BACKENDS",
    "MAX_TRIALS_BUDGET_S",
    "EvalJob",
    "EvaluationSettings",
    "BackendError",
    "SettingsMismatchError",
    "check_backend",
    "episode_complete",
    "evaluation_jobs",
    "evaluation_record",
    "interleave_families",
    "pending_jobs",
    "run_evaluation",
]

BACKENDS = ("local", "ray")
MAX_TRIALS_BUDGET_S = 10.0
"""The wall-clock budget per decision in the trial-capped mode: far above what any
planner's capped trials take, so the cap, not the clock, ends every search."""


class SettingsMismatchError(ValueError):
    """A run folder holds an evaluation with other settings than the one asked for."""


class BackendError(ValueError):
    """A backend or worker count this machine cannot run."""


@dataclass(frozen=True)
class EvaluationSettings:
    """What makes two evaluations comparable; stored in the manifest (``"evaluation"``).

    Attributes:
        methods: registered agent names, in table order.
        split: the scenes' split.
        seed: the agents' seed per episode.
        max_trials: the trial cap of every IS-DESPOT* planner (None: wall-clock budgets).
        method_trials: per-method trial caps that replace ``max_trials`` for those methods
            (e.g. what the 0.1 s budget buys each planner on an idle machine).
        overrides: ``--set`` options per method (``{method: {field: value}}``); the trial
            cap's two fields are added to the planners' at build time.
        threads: torch threads of each worker.
    """

    methods: tuple[str, ...]
    split: str = "test"
    seed: int = 0
    max_trials: int | None = None
    method_trials: Mapping[str, int] = field(default_factory=dict)
    overrides: Mapping[str, Mapping[str, str]] = field(default_factory=dict)
    threads: int = 1

    def trials(self, method: str) -> int | None:
        """The trial cap of ``method`` (None: its wall-clock budget)."""
        return self.method_trials.get(method, self.max_trials)


@dataclass(frozen=True)
class EvalJob:
    """One episode to run: a method on a scene with a seed."""

    method: str
    scene_id: str
    seed: int

    @property
    def filename(self) -> str:
        return episode_filename(self.method, self.scene_id, self.seed)


def interleave_families(scenes: Sequence[Scene]) -> list[Scene]:
    """The scenes round-robin over their families (each family's own order kept): the
    first scene of every family, then the second, ..., so a prefix covers every family."""
    by: dict[str, list[Scene]] = {}
    for sc in scenes:
        by.setdefault(sc.family, []).append(sc)
    rank = {id(sc): i for group in by.values() for i, sc in enumerate(group)}
    fam = {f: k for k, f in enumerate(by)}
    return sorted(scenes, key=lambda sc: (rank[id(sc)], fam[sc.family]))


def evaluation_jobs(methods: Sequence[str], scenes: Sequence[Scene], seed: int) -> list[EvalJob]:
    """Every (method, scene) pair, scene by scene (each scene's methods together), the
    scenes round-robin over the families (:func:`interleave_families`)."""
    return [EvalJob(m, sc.scene_id, seed) for sc in interleave_families(scenes)
            for m in methods]


def episode_complete(path: Path) -> bool:
    """Whether ``path`` is a readable episode file with its summary (an episode that ended)."""
    if not path.is_file():
        return False
    try:
        return read_episode(path).complete
    except RecordingError:
        return False


def pending_jobs(run_dir: Path, jobs: Sequence[EvalJob]) -> list[EvalJob]:
    """The jobs whose episode file in ``run_dir`` is missing or incomplete."""
    return [j for j in jobs if not episode_complete(run_dir / j.filename)]


def method_overrides(method: str, settings: EvaluationSettings, planner: bool) -> dict[str, str]:
    """The ``--set`` options of ``method`` in this evaluation: its own plus, for an
    IS-DESPOT* planner (``planner``: :func:`~hyplan.agents.registry.takes_settings`) in the
    trial-capped mode, the cap and the budget that never binds."""
    out = dict(settings.overrides.get(method, {}))
    cap = settings.trials(method)
    if cap is not None and planner:
        out.setdefault("search.max_trials", str(cap))
        out.setdefault("search.time_budget_s", str(MAX_TRIALS_BUDGET_S))
    return out


TRIAL_FIELDS = ("search.max_trials", "search.time_budget_s")
"""The fields that the trial-capped mode sets; ``--set`` may not set them as well."""


def build_agents(sim: Simulator, settings: EvaluationSettings) -> dict[str, tuple[Agent, dict]]:
    """Every method's agent, built once, as the workers will build it, with its options.

    Raises :class:`~hyplan.agents.overrides.OverrideError` naming the method: an option the
    method refuses, a trial cap for a method that is no IS-DESPOT* planner, or a trial cap
    given both as ``--max-trials`` and as ``--set search.max_trials``.
    """
    out: dict[str, tuple[Agent, dict]] = {}
    for m in settings.methods:
        own = dict(settings.overrides.get(m, {}))
        planner = takes_settings(m)
        cap = settings.trials(m)
        if m in settings.method_trials and not planner:
            raise OverrideError(f"--max-trials {m}={cap}: {m} is not an IS-DESPOT* planner "
                                "(it has no trials to cap)")  # fmt: skip
        if cap is not None and planner:
            both = [f for f in TRIAL_FIELDS if f in own]
            if both:
                raise OverrideError(f"{m}: --max-trials and --set {both[0]} both set its trial "
                                    "cap or budget; give one of them")  # fmt: skip
        opts = method_overrides(m, settings, planner)
        try:
            agent = make_agent(m, sim, opts or None)
        except OverrideError as err:
            raise OverrideError(f"{m}: {err}") from None
        out[m] = (agent, opts)
    return out


def check_backend(backend: str, workers: int) -> None:
    """Raise :class:`BackendError` for a backend or worker count that cannot run here."""
    if backend not in BACKENDS:
        raise BackendError(f"unknown backend {backend!r}; allowed: {', '.join(BACKENDS)}")
    if workers < 1:
        raise BackendError(f"workers must be >= 1, got {workers}")
    cores = os.cpu_count() or 1
    if backend == "local" and workers > cores:
        raise BackendError(f"{workers} workers on {cores} cores: planning budgets are "
                           "wall-clock, so use at most one process per core")  # fmt: skip
    if backend == "ray":
        import importlib.util

        if importlib.util.find_spec("ray") is None:
            raise BackendError("--backend ray needs the optional Ray extra: "
                               "pip install 'hyplan[ray]' (or use --backend local)")


def evaluation_record(settings: EvaluationSettings, opts: Mapping[str, Mapping[str, str]]
                      ) -> dict[str, Any]:
    """The manifest's ``evaluation`` entry: split, seed and each method's effective
    ``--set`` options (its trial cap included)."""
    return {"split": settings.split, "seed": settings.seed,
            "methods": {m: dict(sorted(opts[m].items())) for m in settings.methods}}


def check_settings(run_dir: Path, record: Mapping[str, Any]) -> None:
    """Raise :class:`SettingsMismatchError` if ``run_dir`` holds an evaluation made with
    other settings: another split or seed, or other options for a method both have (new
    methods may join an evaluation)."""
    manifest = load_manifest(run_dir) or {}
    old = manifest.get("evaluation")
    if old is None:
        # A folder of a run made without the evaluation's record (the demo, a training
        # run's episodes, an older single-agent run): its split and seed still bind.
        old = {k: manifest[k] for k in ("split", "seed") if k in manifest}
        if not old:
            return
        old["methods"] = {}
    diff = [f"{k}: recorded {old.get(k)!r}, asked {record[k]!r}" for k in ("split", "seed")
            if k in old and old.get(k) != record[k]]  # fmt: skip
    old_methods = old.get("methods") or {}
    for m, o in record["methods"].items():
        if m in old_methods and old_methods[m] != o:
            diff.append(f"{m} options: recorded {old_methods[m]}, asked {o}")
    if diff:
        raise SettingsMismatchError(
            f"{run_dir} holds an evaluation with other settings ({'; '.join(diff)}); "
            "use another --out or the same settings"
        )


# -- workers -------------------------------------------------------------------------------
_WORKER: dict[str, Any] = {}
"""Per worker process: the simulator, the agents built so far and the thread count."""


def _init_worker(threads: int, *, ignore_interrupt: bool = False) -> None:
    import torch

    if ignore_interrupt:
        # A worker process: Ctrl-C reaches the parent, which ends the workers itself (an
        # episode cut short leaves only its part file); no traceback per worker.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(threads)
    _WORKER.clear()
    _WORKER["threads"] = threads


def _agent_key(method: str, overrides: Mapping[str, str]) -> tuple[Any, ...]:
    return (method, tuple(sorted(overrides.items())))


def _adopt_agents(sim: Simulator, built: Mapping[str, tuple[Agent, Mapping[str, str]]]) -> None:
    """This process runs the episodes itself: its workers' cache takes the agents the
    evaluation built (each agent is built once per process)."""
    _WORKER["sim"] = sim
    agents = _WORKER.setdefault("agents", {})
    for m, (agent, opts) in built.items():
        agents[_agent_key(m, opts)] = agent


def _worker_agent(method: str, overrides: Mapping[str, str], scene: Scene) -> tuple[Agent, Any]:
    """The worker's agent of ``method`` with ``overrides`` (built on first use) and its
    simulator; warmed up once, on the first scene it plays."""
    if "sim" not in _WORKER:
        _WORKER["sim"] = Simulator()
    sim = _WORKER["sim"]
    key = _agent_key(method, overrides)
    agents = _WORKER.setdefault("agents", {})
    if key not in agents:
        agents[key] = make_agent(method, sim, dict(overrides) or None)
    warmed = _WORKER.setdefault("warmed", set())
    if key not in warmed:
        warm_up(agents[key], scene, sim)
        warmed.add(key)
    return agents[key], sim


def run_job(run_dir: str, job: EvalJob, overrides: Mapping[str, str], split: str,
            threads: int = 1) -> dict[str, Any]:
    """Run and record one episode in this process (a worker's task); the outcome as a dict."""
    if _WORKER.get("threads") != threads:
        _init_worker(threads)
    scene = parse_scene_id(job.scene_id)
    agent, sim = _worker_agent(job.method, overrides, scene)
    run = RunWriter.attach(run_dir, **RUN_WRITER_OPTIONS)
    out = record_episode(run, scene, agent, sim, job.seed)
    return dataclasses.asdict(out)


# -- the evaluation ------------------------------------------------------------------------
def run_evaluation(
    run_dir: Path,
    scenes: Sequence[Scene],
    settings: EvaluationSettings,
    *,
    workers: int = 1,
    backend: str = "local",
    progress: Callable[[EpisodeOutcome], None] | None = None,
    on_plan: Callable[[int, int], None] | None = None,
) -> list[EpisodeOutcome]:
    """Run every method of ``settings`` on ``scenes`` into ``run_dir``; see the module.

    Args:
        run_dir: the run folder (created; an existing one is resumed).
        scenes: the scenes, the same for every method.
        settings: methods, split, seed, trial cap, ``--set`` options, threads.
        workers: parallel episodes (local processes or Ray tasks); 1 runs in this process.
        backend: ``local`` or ``ray``.
        progress: called with each finished episode's outcome.
        on_plan: called once with (episodes to run, episodes already recorded).

    Returns:
        The outcomes of the episodes run by this call (not the ones found recorded).

    Raises:
        BackendError: an unknown backend, ``workers < 1``, more local workers than cores,
            Ray without its extra, or ``run_dir`` is a file.
        SettingsMismatchError: ``run_dir`` holds an evaluation with other settings.
        RunLockedError: another process writes into ``run_dir``.
        UnknownAgentError, CheckpointError, OverrideError: from building the agents.
    """
    check_backend(backend, workers)
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise BackendError(f"{run_dir} is a file, not a run folder")
    sim = Simulator()
    built = build_agents(sim, settings)
    opts = {m: o for m, (_, o) in built.items()}
    record = evaluation_record(settings, opts)
    check_settings(run_dir, record)  # before the folder is made or locked
    with run_lock(run_dir):
        check_settings(run_dir, record)  # again: another run may have written it meanwhile
        old = (load_manifest(run_dir) or {}).get("evaluation") or {}
        record["methods"] = {**(old.get("methods") or {}), **record["methods"]}
        open_run(run_dir, [a for a, _ in built.values()], sim, settings.split, settings.seed,
                 len(scenes), extra={"evaluation": record}).close()
        jobs = evaluation_jobs(settings.methods, scenes, settings.seed)
        todo = pending_jobs(run_dir, jobs)
        if on_plan is not None:
            on_plan(len(todo), len(jobs) - len(todo))
        if backend == "ray":
            return _run_ray(run_dir, todo, opts, settings, workers, progress)
        if workers == 1:
            _init_worker(settings.threads)
            _adopt_agents(sim, built)
            return [_done(run_job(str(run_dir), j, opts[j.method], settings.split,
                                  settings.threads), progress) for j in todo]  # fmt: skip
        return _run_local(run_dir, todo, opts, settings, workers, progress)


def _done(result: dict[str, Any], progress: Callable[[EpisodeOutcome], None] | None
          ) -> EpisodeOutcome:
    out = EpisodeOutcome(**result)
    if progress is not None:
        progress(out)
    return out


def _run_local(run_dir: Path, todo: list[EvalJob], opts: dict[str, dict[str, str]],
               settings: EvaluationSettings, workers: int,
               progress: Callable[[EpisodeOutcome], None] | None) -> list[EpisodeOutcome]:
    from concurrent.futures import ProcessPoolExecutor, as_completed

    ctx = multiprocessing.get_context("spawn")
    out: list[EpisodeOutcome] = []
    pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_start,
                               initargs=(settings.threads,))  # fmt: skip
    futures = [pool.submit(run_job, str(run_dir), j, opts[j.method], settings.split,
                           settings.threads) for j in todo]  # fmt: skip
    try:
        for f in as_completed(futures):
            out.append(_done(f.result(), progress))
    except BaseException:
        # Stop at once (Ctrl-C, a failing episode): the workers' unfinished episodes are
        # part files that the next run recovers and runs again.
        procs = list(getattr(pool, "_processes", {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            proc.terminate()
        for proc in procs:
            proc.join(5)
        raise
    pool.shutdown()
    return out


def _worker_start(threads: int) -> None:
    _init_worker(threads, ignore_interrupt=True)


def _run_ray(run_dir: Path, todo: list[EvalJob], opts: dict[str, dict[str, str]],
             settings: EvaluationSettings, workers: int,
             progress: Callable[[EpisodeOutcome], None] | None) -> list[EpisodeOutcome]:
    import ray

    if not ray.is_initialized():
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    task = ray.remote(num_cpus=1)(run_job)
    pending = [task.remote(str(run_dir), j, opts[j.method], settings.split, settings.threads)
               for j in todo]  # fmt: skip
    out: list[EpisodeOutcome] = []
    try:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            out.append(_done(ray.get(ready[0]), progress))
    except BaseException:
        for ref in pending:
            ray.cancel(ref)
        raise
    return out
