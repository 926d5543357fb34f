"""The one switch between the compiled (numba) kernels and their numpy references.

Every hot function of the project has two twins that compute the same thing: a readable
numpy reference and a compiled numba kernel (STYLE.md: "a fast kernel lives next to a slow
reference version, and a test holds them equal"). This switch picks one for all of them:
the simulator's step (:meth:`envs.sim.Simulator.step`), the driving model's step, bounds
and observation keys (:mod:`planners.driving.model`) and the search's bookkeeping
(:mod:`planners.search`). ``envs`` is the lowest package, so the switch lives here and
the planners import it.

The default is ``"numba"``. Tests run the references inside ``with use_backend("numpy"):``.
The value is a :class:`contextvars.ContextVar`: a ``with`` block changes it for the current
thread (and asyncio task) only; a new thread starts at the default.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from typing import Literal, cast

__all__ = ["BACKENDS", "Backend", "check_backend", "get_backend", "resolve_backend", "use_backend"]

Backend = Literal["numba", "numpy"]
BACKENDS: tuple[Backend, ...] = ("numba", "numpy")
DEFAULT_BACKEND: Backend = "numba"

_CURRENT: ContextVar[Backend] = ContextVar("hyplan_backend", default=DEFAULT_BACKEND)


def check_backend(name: str) -> Backend:
    """``name`` as a :data:`Backend`; ValueError naming the allowed values otherwise."""
    if name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r}; allowed: {', '.join(BACKENDS)}")
    return cast(Backend, name)


def get_backend() -> Backend:
    """The backend in force: ``"numba"`` (compiled kernels) or ``"numpy"`` (references)."""
    return _CURRENT.get()


def resolve_backend(override: str | None) -> Backend:
    """An explicit override if given (checked), else the switch (:func:`get_backend`)."""
    return get_backend() if override is None else check_backend(override)


@contextmanager
def use_backend(name: str) -> Iterator[Backend]:
    """Run the block with backend ``name``; the previous one is restored on exit.

    Example::

        with use_backend("numpy"):
            reference = search(model, lower, upper, config, rng)
    """
    token = _CURRENT.set(check_backend(name))
    try:
        yield get_backend()
    finally:
        _CURRENT.reset(token)
