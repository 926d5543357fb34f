"""Browser replay of recorded HyPlan episodes (DESIGN.md, "viewer/").

:func:`serve` starts the viser app on an MCAP file or a run folder and returns the running
:class:`ViewerApp` (non-blocking); :func:`serve_forever` blocks until Ctrl-C;
:func:`main` does both.
Reads the files only, through :mod:`hyplan.recording`: no env, planner or torch import.
"""

from viewer.app import ViewerApp, main, serve, serve_forever
from viewer.catalog import Catalog, EpisodeEntry

__all__ = ["Catalog", "EpisodeEntry", "ViewerApp", "main", "serve", "serve_forever"]
