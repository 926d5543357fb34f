"""Browser replay of recorded HyPlan episodes (DESIGN.md, "viewer/").

:func:`serve` starts the viser app on an MCAP file or a run folder and returns the running
:class:`ViewerApp` (non-blocking); :func:`serve_forever` blocks until Ctrl-C;
:func:`main` does both. :func:`check_address` refuses a host or port it cannot listen on
before viser starts (its server thread would die and leave the caller waiting).
Reads the files only, through :mod:`hyplan.recording`: no env, planner or torch import.
"""

from viewer.app import (
    ViewerApp,
    ViewerError,
    check_address,
    is_loopback,
    main,
    serve,
    serve_forever,
)
from viewer.catalog import Catalog, EpisodeEntry

__all__ = ["Catalog", "EpisodeEntry", "ViewerApp", "ViewerError", "check_address", "is_loopback",
           "main", "serve", "serve_forever"]  # fmt: skip
