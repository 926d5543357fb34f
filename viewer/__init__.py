"""Browser replay of recorded HyPlan episodes (DESIGN.md, "viewer/").

:func:`serve` starts the viser app on an MCAP file or a run folder and returns the running
:class:`ViewerApp` (non-blocking); :func:`main` serves until interrupted (``hyplan view``).
Reads the files only, through :mod:`hyplan.recording`: no env, planner or torch import.
"""

from viewer.app import ViewerApp, main, serve
from viewer.catalog import Catalog, EpisodeEntry

__all__ = ["Catalog", "EpisodeEntry", "ViewerApp", "main", "serve"]
