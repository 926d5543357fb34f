"""No import circle anywhere in the project, and the packages' one-way arrows (DESIGN.md).

The graph is read from the source (every ``import`` statement, at module level or inside a
function, since a lazy import that closes a circle is a circle all the same). Importing
``a.b.c`` from outside package ``a`` also runs ``a/__init__`` and ``a/b/__init__``; inside
its own package a module does not re-run its package's ``__init__``, so those edges are
left out (Python handles a submodule importing its own package's siblings).

The viewer is held tighter than its package arrow: of the project it imports
``hyplan.recording`` alone, read from the source, and a fresh interpreter that imports it and
replays a small run holds no module of envs, planners, calibration, torch, numba or any
``hyplan`` module beyond the recording package (and the leaf ``hyplan.keys`` it uses).
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("envs", "planners", "calibration", "hyplan", "viewer")
# Which package may import which (DESIGN.md "Packages and the one-way arrows"); the viewer
# reads hyplan's MCAP reader only, and hyplan reaches the viewer only in `hyplan view`.
ALLOWED = {
    "envs": set(),
    "planners": {"envs"},
    "calibration": set(),
    "hyplan": {"envs", "planners", "calibration", "viewer"},
    "viewer": {"hyplan"},
}
VIEWER_MAY_IMPORT = "hyplan.recording"
"""The one project package the viewer reads (DESIGN.md "Recording"), with its submodules."""


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _imports(path: Path, name: str, modules: dict[str, Path]) -> set[str]:
    """Project modules ``name`` imports (resolved to the longest known module name)."""
    is_pkg = path.name == "__init__.py"
    found: set[str] = set()
    tree = ast.parse(path.read_text(), str(path))
    typing_only = {  # imports under `if TYPE_CHECKING:` never run
        id(n) for node in ast.walk(tree)
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
        for stmt in node.body for n in ast.walk(stmt)
    }  # fmt: skip
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = name.split(".") if is_pkg else name.split(".")[:-1]
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join([*anchor, *([base] if base else [])])
            targets = [f"{base}.{a.name}" for a in node.names] + [base]
        for t in targets:
            parts = t.split(".")
            for k in range(len(parts), 0, -1):
                cand = ".".join(parts[:k])
                if cand in modules:
                    if (name + ".").startswith(cand + "."):
                        break  # its own package's __init__: already running
                    found.add(cand)
                    # Parent packages' __init__ run too, unless they contain `name`.
                    for j in range(1, k):
                        parent = ".".join(parts[:j])
                        if parent in modules and not (name + ".").startswith(parent + "."):
                            found.add(parent)
                    break
    found.discard(name)
    return found


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(path, name, modules) for name, path in modules.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_planted_circle() -> None:
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(g) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_circle_in_the_project() -> None:
    graph = _graph()
    assert len(graph) > 50  # the walk found the project
    assert _cycles(graph) == []


def test_packages_import_only_to_their_left() -> None:
    bad = []
    for mod, deps in _graph().items():
        pkg = mod.split(".")[0]
        for d in deps:
            other = d.split(".")[0]
            if other != pkg and other not in ALLOWED[pkg]:
                bad.append(f"{mod} -> {d}")
    assert bad == []


def _viewer_reaches_beyond_recording(graph: dict[str, set[str]]) -> list[str]:
    """Edges from a viewer module to a project module other than ``hyplan.recording``'s.

    ``hyplan`` itself counts as allowed only while its ``__init__`` imports nothing: it runs
    as ``hyplan.recording``'s parent package.
    """
    bad = []
    for mod, deps in graph.items():
        if mod.split(".")[0] != "viewer":
            continue
        for d in deps:
            inside = d.split(".")[0] == "viewer" or d == VIEWER_MAY_IMPORT or d.startswith(
                VIEWER_MAY_IMPORT + ".")
            if not inside and not (d == "hyplan" and not graph.get("hyplan")):
                bad.append(f"{mod} -> {d}")
    return sorted(bad)


def test_the_viewer_rule_catches_a_planted_import() -> None:
    g = {"viewer.a": {"hyplan", "hyplan.recording", "hyplan.recording.reader", "viewer.b"},
         "viewer.b": {"hyplan", "hyplan.agents.registry", "hyplan.agents"},
         "hyplan": set(), "hyplan.recording": set()}
    assert _viewer_reaches_beyond_recording(g) == [
        "viewer.b -> hyplan.agents", "viewer.b -> hyplan.agents.registry"]
    assert _viewer_reaches_beyond_recording({**g, "hyplan": {"envs"}}) == [
        "viewer.a -> hyplan", "viewer.b -> hyplan", "viewer.b -> hyplan.agents",
        "viewer.b -> hyplan.agents.registry"]


def test_the_viewer_imports_only_hyplan_recording() -> None:
    graph = _graph()
    assert any(m.startswith("viewer.") for m in graph)
    assert _viewer_reaches_beyond_recording(graph) == []


_FORBIDDEN_ROOTS = ("envs", "planners", "calibration", "torch", "torchrl", "tensordict",
                    "numba")
_REPLAY = """
import json, sys
import viewer
after_import = sorted(sys.modules)
from viewer.catalog import Catalog
run = sys.argv[1]
cat = Catalog.scan(run)
app = viewer.serve(run, port=int(sys.argv[2]))
try:
    shown = {"methods": cat.methods, "episodes": []}
    for entry in cat.entries:
        app.load(entry)
        app.set_step(app.n_steps - 1)
        shown["episodes"].append([entry.method, [list(b.dimensions) for b in app.exo_handles]])
finally:
    app.stop()
print(json.dumps({"after_import": after_import, "after_replay": sorted(sys.modules),
                  "shown": shown}))
"""


def _outside_recording(modules: list[str]) -> list[str]:
    out = []
    for m in modules:
        root = m.split(".")[0]
        if root in _FORBIDDEN_ROOTS or (root == "hyplan" and m not in ("hyplan", "hyplan.keys")
                                        and not m.startswith(VIEWER_MAY_IMPORT)):
            out.append(m)
    return out


def test_importing_and_running_the_viewer_loads_no_simulator(tmp_path: Path) -> None:
    """A fresh interpreter imports ``viewer``, scans a two-method run folder (with its
    manifest) and draws every episode: no envs, planners, torch or hyplan.agents module is
    loaded at any point."""
    from hyplan.recording import RunWriter
    from tests.viewer.conftest import LAYOUT, _meta, write_episode

    run = RunWriter(tmp_path / "run", {"methods": ["zeta", "alpha"], "split": "test"})
    cars = {**LAYOUT, "exo_kinds": [("PEDESTRIAN", 0.5, 0.7), ("CAR", 4.0, 1.6)]}
    for method, seed in (("alpha", 0), ("zeta", 1)):
        write_episode(run.path_for(method, "S1/test/0000", seed),
                      _meta(method, "S1/test/0000", seed), 6, "goal",
                      layout=cars if method == "zeta" else None, planner=False)
    run.close()
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root)}
    port = 19000 + os.getpid() % 1000
    proc = subprocess.run([sys.executable, "-c", _REPLAY, str(run.run_dir), str(port)],
                          capture_output=True, text=True, cwd=root, env=env, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert "viewer.app" in got["after_import"] and "hyplan.recording.reader" in got["after_import"]
    assert _outside_recording(got["after_import"]) == []
    assert _outside_recording(got["after_replay"]) == []
    # The replay ran: the manifest's order, and each file's recorded (or default) sizes.
    assert got["shown"]["methods"] == ["zeta", "alpha"]
    assert got["shown"]["episodes"] == [["alpha", [[0.6, 0.6, 1.8]]],
                                        ["zeta", [[0.5, 0.7, 1.8]]]]


def test_the_module_check_sees_a_simulator_module() -> None:
    assert _outside_recording(["viewer", "hyplan", "hyplan.keys", "hyplan.recording.reader",
                               "numpy"]) == []
    assert _outside_recording(["envs.sim", "torch", "hyplan.agents.registry", "hyplan.cli",
                               "calibration"]) == ["envs.sim", "torch", "hyplan.agents.registry",
                                                   "hyplan.cli", "calibration"]
