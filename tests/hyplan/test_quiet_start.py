"""A quiet start: the ``hyplan`` command prints no warning of its own.

``hyplan simulate`` / ``evaluate`` / ``demo`` look for numba kernels that will compile by
scanning every loaded module (``cold_kernel_modules``); ``isinstance`` on each attribute
read ``torch.distributed.reduce_op.__class__``, which warns (a FutureWarning) in torch 2.x.
"""

from __future__ import annotations

import subprocess
import sys
import warnings

import pytest

from hyplan import cli


def test_the_kernel_scan_reads_no_attribute_that_warns() -> None:
    import torch.distributed  # noqa: F401  (its deprecated reduce_op is what warned)

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cli.cold_kernel_modules()


@pytest.mark.parametrize("args", [["--help"], ["scenes"], ["scenes", "--scenario", "S9"]])
def test_help_and_scenes_print_no_warning(args: list[str]) -> None:
    proc = subprocess.run([sys.executable, "-m", "hyplan.cli", *args], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "Warning" not in proc.stdout + proc.stderr, proc.stderr
