"""The hybrid baselines' training episodes in several processes, in rounds.

HyLEAP, LEADER and HyLEAR train on whole episodes that their planner (or, for HyLEAR,
its learner guided by IS-DESPOTp) drives through :func:`hyplan.agents.run_episode`. The
search, not the network, is what an episode costs (HyLEAP 0.1-0.5 s per decision), so a
batched network call would not speed their collection; driving several episodes at once
in worker processes does (one torch thread each, no more workers than cores).

:class:`EpisodePool` does that in **rounds**: the learner hands the pool its current
weights and the indices of the next ``workers`` episodes; each worker drives one of them
with exactly those weights (its own copy of the network, agent and simulator) and returns
what the method learns from; the learner then updates once per episode, in episode order,
and starts the next round with the new weights. Episode ``e``'s scene and seeds are
functions of ``e`` alone, so a round's results do not depend on which worker drove which
episode, nor on the machine's timing when the searches are trial-capped: a run is the same
run with worker processes (``backend="process"``) as with the same rounds driven one after
the other in this process (tested), and with one worker it is the sequential training
(every episode on the weights of all updates before it). With ``n`` workers the weights an
episode is driven with lag by up to ``n - 1`` episodes' updates, as in any asynchronous
actor-learner scheme (the reference ran its planner beside the learner, REFERENCE.md 8).

A job (:class:`EpisodeJob`) is a picklable object: ``setup()`` builds the worker's state
once (network, agent, simulator, numba warm-up), ``job(weights, task)`` drives the episode
``task`` names (its index, or a tuple that starts with it) with ``weights`` (a state dict)
and returns a picklable result.
"""

from __future__ import annotations

import multiprocessing
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol

import torch

__all__ = ["EpisodeJob", "EpisodePool", "checkpoint_due", "pool_workers"]


class EpisodeJob(Protocol):
    """What a worker runs: built once by :meth:`setup`, then called per episode."""

    def setup(self) -> None: ...

    def __call__(self, weights: Mapping[str, torch.Tensor], task: Any) -> Any: ...


def pool_workers(num_collectors: int, backend: str, method: str, record: bool) -> int:
    """The baselines' episode workers from the run's ``num_collectors`` and ``backend``.

    ``backend="direct"`` runs one worker in this process; ``"process"`` runs
    ``num_collectors`` worker processes (one is this process, too).

    Raises:
        ValueError: Ray (the baselines' pool is local processes), ``direct`` with several
            collectors, or MCAP recording with several workers.
    """
    if backend == "ray":
        raise ValueError(f"{method} trains its episodes in local processes: "
                         "backend 'direct' or 'process', not 'ray'")  # fmt: skip
    if backend == "direct" and num_collectors != 1:
        raise ValueError("backend='direct' runs one collector; use --backend process")
    n = num_collectors if backend == "process" else 1
    if n > 1 and record:
        raise ValueError(f"{method}: recording training episodes (--record) needs one "
                         "collector; pass --no-record with --num-collectors > 1")  # fmt: skip
    return n


def checkpoint_due(before: int, after: int, every: int) -> bool:
    """A round took the episode count from ``before`` to ``after``: did it pass a multiple
    of ``every`` (the checkpoint is written then, as after every ``every`` episodes)?"""
    return after // every > before // every


_JOB: Any = None  # the worker process's job (set by _init)


def _init(job: EpisodeJob, threads: int) -> None:
    global _JOB
    torch.set_num_threads(threads)
    job.setup()
    _JOB = job


def _run(args: tuple[Mapping[str, torch.Tensor], Any]) -> Any:
    weights, task = args
    return _JOB(weights, task)


class EpisodePool:
    """Drives rounds of episodes with given weights (module docstring).

    Args:
        job: the picklable per-worker job.
        workers: episodes per round.
        processes: run each round's episodes in ``workers`` spawned processes; False
            drives them one after the other in this process with one job (the same
            results; tests and ``workers == 1``).
        threads: torch threads of each worker process.

    Use as a context manager (the processes are shut down on exit).
    """

    def __init__(self, job: EpisodeJob, workers: int = 1, processes: bool = False,
                 threads: int = 1) -> None:  # fmt: skip
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.job, self.workers, self.threads = job, workers, threads
        self._pool: Any = None
        if processes and workers > 1:
            ctx = multiprocessing.get_context("spawn")
            self._pool = ctx.Pool(workers, initializer=_init, initargs=(job, threads))
        else:  # the job's network initialisation must not move the learner's torch RNG
            with torch.random.fork_rng(devices=[]):
                job.setup()

    def round(self, weights: Mapping[str, torch.Tensor], tasks: Sequence[Any]) -> list[Any]:
        """Drive the episodes ``tasks`` name (at most ``workers``) with ``weights``;
        the results in the order of ``tasks``."""
        if len(tasks) > self.workers:
            raise ValueError(f"a round drives at most {self.workers} episodes")
        # a copy: the learner's updates must not reach an episode of this round
        frozen = {k: v.detach().clone() for k, v in weights.items()}
        if self._pool is None:
            return [self.job(frozen, t) for t in tasks]
        return self._pool.map(_run, [(frozen, t) for t in tasks], chunksize=1)

    def next_round(
        self,
        weights: Mapping[str, torch.Tensor],
        first: int,
        stop: int,
        task: Callable[[int], Any] = lambda e: e,
    ) -> tuple[list[int], list[Any], float]:
        """Drive the next round: episodes ``first, first + 1, ...`` (at most ``workers``,
        none from ``stop`` on), each named to its job by ``task(e)``.

        Returns:
            The round's episode indices, their results in that order, and the round's wall
            time per episode (s).
        """
        t0 = time.perf_counter()
        episodes = list(range(first, min(first + self.workers, stop)))
        results = self.round(weights, [task(e) for e in episodes])
        return episodes, results, (time.perf_counter() - t0) / max(len(episodes), 1)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None

    def __enter__(self) -> EpisodePool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
