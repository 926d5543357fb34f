"""The code version stored with every checkpoint and run: package version + git commit."""

from __future__ import annotations

import subprocess
from functools import cache
from importlib import metadata
from pathlib import Path


def package_version() -> str:
    """The installed ``hyplan`` version, or ``"0+unknown"`` when running from a bare tree.

    Checkpoints compare this one (a commit does not invalidate the shipped weights)."""
    try:
        return metadata.version("hyplan")
    except metadata.PackageNotFoundError:
        return "0+unknown"


@cache
def code_version() -> str:
    """``"0.1.0+g<sha>[.dirty]"`` inside a git checkout, else the package version: what
    runs record in their manifest."""
    version = package_version()
    root = Path(__file__).resolve().parent.parent
    try:
        sha = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return version
    return f"{version}+g{sha}{'.dirty' if dirty else ''}" if sha else version
