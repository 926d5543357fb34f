"""The API reference builds, and no reference in a docstring is broken (``make docs``).

The build runs in its own process, as ``make docs`` runs it: pdoc imports every module of
the project and the build patches pdoc's docstring conversion, neither of which belongs in
the test process.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BUILD = ROOT / "docs" / "build_api.py"

needs_pdoc = pytest.mark.skipif(importlib.util.find_spec("pdoc") is None,
                                reason="pdoc is not installed (pip install -e '.[docs]')")


def _load_build():
    spec = importlib.util.spec_from_file_location("hyplan_build_api", BUILD)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_role_targets_are_read_as_sphinx_reads_them() -> None:
    build = _load_build()
    assert build._role_target("~hyplan.agents.base.Agent") == "hyplan.agents.base.Agent"
    assert build._role_target("the agent <hyplan.agents.base.Agent>") == "hyplan.agents.base.Agent"
    assert build._role_target("search()") == "search"
    assert build._role_target("!NotLinked") is None


def test_a_reference_to_nothing_is_reported_by_name(tmp_path: Path) -> None:
    build = _load_build()
    assert build.resolves("planners.search.search", "envs", "")
    assert build.resolves(".loop.search", "planners.search", "")  # relative, in a package
    assert build.resolves("DespotConfig.max_trials", "planners.search.config", "")  # a field
    assert build.resolves("max_trials", "planners.search.config", "DespotConfig")  # in class
    assert not build.resolves("planners.search.no_such_function", "envs", "")
    assert not build.resolves("NoSuchClass", "envs", "")


def test_a_dead_local_link_is_found(tmp_path: Path) -> None:
    build = _load_build()
    (tmp_path / "a.html").write_text('<h1 id="top">A</h1><a href="b.html">b</a>'
                                     '<a href="#top">top</a><a href="https://x.org">x</a>')
    assert build.dead_links(tmp_path) == [("a.html", "b.html")]
    (tmp_path / "b.html").write_text('<a href="a.html#nowhere">a</a>')
    assert build.unlink_dead_anchors(tmp_path) == 1  # pdoc's link to an unrendered member
    assert build.dead_links(tmp_path) == []


@needs_pdoc
@pytest.mark.slow  # pdoc imports and renders about 110 modules: 30-60 s on two cores
def test_make_docs_builds_the_reference_with_no_broken_reference(tmp_path: Path) -> None:
    out = tmp_path / "api"
    proc = subprocess.run([sys.executable, str(BUILD), "--out", str(out)], cwd=ROOT,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "broken" not in proc.stdout and ", ok;" in proc.stdout, proc.stdout
    for page in ("index.html", "envs.html", "planners/search.html", "hyplan/agents/base.html"):
        assert (out / page).is_file(), page
    # A reference of the docs became a link: CTS2Env (loaded lazily by envs) is on its page.
    assert 'id="CTS2Env"' in (out / "envs.html").read_text(encoding="utf-8")
