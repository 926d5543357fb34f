"""Several scenes' searches in lockstep, their critic calls batched into one forward pass.

HyPlan's training planner asks the critic once per expansion for that expansion's new
belief nodes, a handful at K = 100 (3-5: three actions times one or two observation
branches), and a NavPPO forward pass has a fixed cost of about a millisecond on this
project's CPU whatever its batch (the convolutions' set-up, the LSTM step and the heads:
``hyplan bench nn``). With B scenes per collector (``hyplan train --planner-envs B``) the
B decisions of a step run in B threads; a search's critic call waits until every search
still planning has asked too (or finished), and one forward pass evaluates all their
nodes. The threads take turns (one runs until its search asks the critic, then the
next), so the searches' own work stays serial: what is saved is the network's per-call
cost, not the rest (``docs/training.md``, "HyPlan's collection in lockstep").

Each search's result depends only on its own tree and the values of its own nodes; a
node's value does not depend on the other nodes of the batch (tested, to float rounding).
With MC dropout on, each call's masks are drawn from the generator that call brings (its
agent's), ``[n, F, H]`` for its ``n`` nodes, as that agent's own call would draw them: a
search in lockstep sees the masks it sees alone.
The searches' wall-clock budgets count the time they wait for each other, so lockstep
collection is meant for trial-capped searches (``--max-trials``, a budget that does not
bind); :class:`~hyplan.learning.config.TrainConfig` refuses it otherwise.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

import torch

from hyplan.models.navppo import NavPPO, NodeEvaluation

__all__ = ["LockstepEvaluator", "LockstepRunner"]

T = TypeVar("T")
Hidden = tuple[torch.Tensor, torch.Tensor]


class _Request:
    __slots__ = ("done", "error", "generator", "hidden", "images", "passes", "result", "x_in")

    def __init__(self, images: torch.Tensor, x_in: torch.Tensor, hidden: Hidden,
                 passes: int, generator: torch.Generator | None) -> None:  # fmt: skip
        self.images, self.x_in, self.hidden, self.passes = images, x_in, hidden, passes
        self.generator = generator
        self.result: tuple[NodeEvaluation, Hidden] | None = None
        self.error: BaseException | None = None
        self.done = False


class LockstepEvaluator:
    """:meth:`NavPPO.evaluate_nodes_with_state` shared by the searches of several threads.

    The forward pass is the eager encoder, :meth:`NavPPO.lstm_step` and
    :meth:`NavPPO.node_heads` (the same values as ``evaluate_nodes_with_state`` to float
    rounding); the weights may change between calls (a training network).

    A thread that plans registers with :meth:`join` and unregisters with :meth:`leave`
    (:class:`LockstepRunner` does both). A call blocks until every registered thread has
    a call pending or has left; the last one to arrive evaluates every pending call in one
    forward pass per ``passes`` value and hands each its rows. Unregistered calls (no
    thread joined) are evaluated at once, so a single search works as without it.

    MC dropout is on for the calls with ``passes > 1`` and off for the others (the
    network's flag is restored after each pass); a call's masks come from the generator
    it passes (torch's global one if None), drawn in the order of the pending calls. An
    exception of the forward pass is raised in every thread whose nodes it held.

    Attributes:
        calls: forward passes so far; ``requests``: the calls they answered; ``nodes``:
            the belief nodes they evaluated.
    """

    def __init__(self, net: NavPPO) -> None:
        self.net = net
        self._cond = threading.Condition()
        self._active = 0
        self._pending: list[_Request] = []
        self._turn = threading.Lock()
        self._holder: int | None = None
        self.calls = self.requests = self.nodes = 0

    def __getstate__(self) -> dict[str, Any]:  # a policy with it pickles into workers
        state = dict(self.__dict__)
        for k in ("_cond", "_pending", "_turn", "_holder"):
            del state[k]
        state["_active"] = 0
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._cond = threading.Condition()
        self._pending = []
        self._turn = threading.Lock()
        self._holder = None

    def take_turn(self) -> None:
        """Wait until no other planning thread runs, then run (see :class:`LockstepRunner`).

        One thread at a time does its search's work; a thread gives its turn up while it
        waits for a forward pass. Threads that all ran at once contended for the GIL at
        every numpy and torch call: at B = 8 they were no faster (18.5 decisions/s) than
        planning the scenes one after the other (18.9), the batching's saving lost."""
        self._turn.acquire()
        self._holder = threading.get_ident()

    def give_turn(self) -> None:
        """Let another planning thread run."""
        self._holder = None
        self._turn.release()

    def join(self) -> None:
        """Count one more planning thread."""
        with self._cond:
            self._active += 1

    def leave(self) -> None:
        """Count one planning thread less (its search is done); the others' pending calls
        run if they were waiting only for it."""
        with self._cond:
            if self._active <= 0:
                raise RuntimeError("LockstepEvaluator.leave without a join")
            self._active -= 1
            self._run_if_complete()

    def __call__(self, images: torch.Tensor, x_in: torch.Tensor, hidden: Hidden,
                 passes: int | None = None, generator: torch.Generator | None = None,
                 ) -> tuple[NodeEvaluation, Hidden]:  # fmt: skip
        """See :meth:`NavPPO.evaluate_nodes_with_state`."""
        f = self.net.config.mc_passes if passes is None else int(passes)
        req = _Request(images, x_in, hidden, f, generator)
        with self._cond:
            self._pending.append(req)
            self._run_if_complete()
        if not req.done:
            mine = self._holder == threading.get_ident()
            if mine:  # the others' searches run up to their own calls meanwhile
                self.give_turn()
            with self._cond:
                while not req.done:
                    self._cond.wait()
            if mine:
                self.take_turn()
        if req.error is not None:
            raise req.error
        assert req.result is not None
        return req.result

    def _run_if_complete(self) -> None:
        """With the lock held: evaluate the pending calls once every thread has one."""
        if not self._pending or len(self._pending) < self._active:
            return
        batch, self._pending = self._pending, []
        try:
            for f in sorted({r.passes for r in batch}):
                self._evaluate([r for r in batch if r.passes == f], f)
        except BaseException as exc:
            for r in batch:
                if not r.done:
                    r.error, r.done = exc, True
        finally:
            self._cond.notify_all()

    @torch.no_grad()
    def _evaluate(self, reqs: Sequence[_Request], passes: int) -> None:
        sizes = [int(r.images.shape[0]) for r in reqs]
        images = torch.cat([r.images for r in reqs])
        x_in = torch.cat([r.x_in for r in reqs])
        h = torch.cat([r.hidden[0] for r in reqs])
        c = torch.cat([r.hidden[1] for r in reqs])
        net = self.net
        with net.mc_dropout(passes > 1):
            h1, c1 = net.lstm_step(net.encoder.module(images, x_in), (h, c))
            masks = None
            if net.mc_active(passes):  # each call's masks from its own generator
                masks = torch.cat([net.dropout_masks(n, passes, r.generator)
                                   for n, r in zip(sizes, reqs)])  # fmt: skip
            ev = net.node_heads(h1, passes, masks=masks)
        self.calls += 1
        self.requests += len(reqs)
        self.nodes += sum(sizes)
        parts = zip(*(t.split(sizes) for t in (*ev, h1, c1)), strict=True)
        for r, (mean, var, logits, hh, cc) in zip(reqs, parts, strict=True):
            r.result = (NodeEvaluation(mean, var, logits), (hh, cc))
            r.done = True


class LockstepRunner:
    """Runs one call per slot in threads, each registered with a :class:`LockstepEvaluator`.

    The threads take turns (:meth:`LockstepEvaluator.take_turn`): one runs until its
    search asks the critic, then the next, until every search has asked; one forward
    pass answers them all; then again.

    ``map(fn, items)`` returns ``[fn(i, item) for i, item in enumerate(items)]`` (in
    order), computed in up to ``len(items)`` threads that share ``evaluator``. The thread
    pool is made on first use and not pickled (a policy holding a runner pickles).
    """

    def __init__(self, evaluator: LockstepEvaluator) -> None:
        self.evaluator = evaluator
        self._pool: ThreadPoolExecutor | None = None
        self._workers = 0

    def __getstate__(self) -> dict[str, Any]:
        return {"evaluator": self.evaluator}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["evaluator"])  # type: ignore[misc]

    def _executor(self, n: int) -> ThreadPoolExecutor:
        if self._pool is None or self._workers < n:
            if self._pool is not None:
                self._pool.shutdown(wait=True)
            self._pool = ThreadPoolExecutor(max_workers=n, thread_name_prefix="lockstep")
            self._workers = n
        return self._pool

    def map(self, fn: Callable[[int, Any], T], items: Sequence[Any]) -> list[T]:
        """``fn(i, items[i])`` for every slot, the slots' critic calls batched together."""
        n = len(items)
        if n <= 1:
            return [fn(i, x) for i, x in enumerate(items)]
        ev = self.evaluator
        for _ in range(n):  # every slot counts before any starts: none runs alone
            ev.join()

        def slot(i: int) -> T:
            ev.take_turn()
            try:
                return fn(i, items[i])
            finally:
                ev.leave()
                ev.give_turn()

        pool = self._executor(n)
        futures = []
        try:
            for i in range(n):
                futures.append(pool.submit(slot, i))
        finally:  # slots that never started must not hold the others' calls
            for _ in range(n - len(futures)):
                ev.leave()
        return [f.result() for f in futures]

    def close(self) -> None:
        """Stop the threads (a later ``map`` makes new ones)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
            self._workers = 0
