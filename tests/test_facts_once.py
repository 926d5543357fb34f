"""Facts written once (issue 23, "Each fact once"): the discount, the ego size, the grip
speed formula and the version rule each have one definition that the others import.

The grip tests check the one formula against the closed form on a circular arc; the
discount and version tests also scan the library's source, so that a retyped copy fails.
"""

from __future__ import annotations

import ast
import inspect
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from envs.config import DEFAULT_CONFIG, DISCOUNT, EgoConfig

ROOT = Path(__file__).resolve().parents[1]
LIBRARY = ("envs", "planners", "calibration", "hyplan", "viewer")


def _library_files() -> list[Path]:
    return [p for pkg in LIBRARY for p in sorted((ROOT / pkg).rglob("*.py"))]


# --- the discount -----------------------------------------------------------------------

_DISCOUNT_NAMES = {"gamma", "discount"}


def _discount_literals(tree: ast.AST) -> list[int]:
    """Lines where a discount is a number literal: a ``gamma=`` / ``discount=`` default of
    a function or a dataclass field, or ``.get("gamma", <number>)``."""
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            a = node.args
            pos = [*a.posonlyargs, *a.args]
            pairs = list(zip(pos[len(pos) - len(a.defaults):], a.defaults))
            pairs += [(k, d) for k, d in zip(a.kwonlyargs, a.kw_defaults) if d is not None]
            lines += [d.lineno for k, d in pairs
                      if k.arg in _DISCOUNT_NAMES and isinstance(d, ast.Constant)]  # fmt: skip
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            if node.target.id in _DISCOUNT_NAMES and isinstance(node.value, ast.Constant):
                lines.append(node.lineno)
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
              and node.func.attr == "get" and len(node.args) == 2
              and isinstance(node.args[0], ast.Constant) and node.args[0].value in _DISCOUNT_NAMES
              and isinstance(node.args[1], ast.Constant)):  # fmt: skip
            lines.append(node.lineno)
    return lines


def test_the_discount_scan_finds_a_retyped_discount() -> None:
    src = (
        "def f(x, gamma=0.98): ...\n"
        "class C:\n    discount: float = 0.95\n"
        "g = tc.get('gamma', 0.98)\n"
        "def ok(gamma=DISCOUNT, *, discount=DISCOUNT): ...\n"
    )
    assert _discount_literals(ast.parse(src)) == [1, 3, 4]


def test_no_library_module_retypes_the_discount() -> None:
    found = [f"{p.relative_to(ROOT)}:{line}" for p in _library_files()
             for line in _discount_literals(ast.parse(p.read_text(), str(p)))]  # fmt: skip
    assert found == []


def test_the_discount_defaults_are_the_one_value() -> None:
    from hyplan.learning.config import TrainConfig
    from hyplan.learning.hylear import collect_episode
    from planners.search import DespotConfig

    assert DISCOUNT == 0.98  # the paper's gamma (REFERENCE.md 3: the reference's was 0.99)
    assert TrainConfig().gamma == DISCOUNT
    assert DespotConfig().discount == DISCOUNT
    assert inspect.signature(collect_episode).parameters["gamma"].default == DISCOUNT


# --- the ego size -----------------------------------------------------------------------


def test_the_recordings_fallback_ego_size_is_the_simulators_default() -> None:
    """Retyped on purpose (recording does not import envs): held equal here."""
    from hyplan.recording.schemas import DEFAULT_EGO_SIZE_M

    ego = EgoConfig()
    assert DEFAULT_EGO_SIZE_M == (ego.length_m, ego.width_m) == (4.5, 1.8)


def test_the_renderers_default_ego_is_the_simulators() -> None:
    from envs.render import IntentionRenderer

    ego = EgoConfig()
    for fn in (IntentionRenderer.render, IntentionRenderer.render_batch):
        assert inspect.signature(fn).parameters["ego_size"].default == (ego.length_m,
                                                                        ego.width_m)


def test_a_recording_holds_the_simulators_ego_size_not_the_fallback() -> None:
    from envs.scenarios import scenes
    from envs.sim import Simulator
    from hyplan.agents.loop import layout_record

    big = replace(DEFAULT_CONFIG, ego=replace(DEFAULT_CONFIG.ego, length_m=5.25, width_m=2.05))
    scene = scenes("S1", "test", limit=1)[0]
    assert layout_record(scene, Simulator(big))["ego_size"] == (5.25, 2.05)


# --- the grip speed ---------------------------------------------------------------------


def _arc(radius: float, step_rad: float, n: int) -> np.ndarray:
    th = step_rad * np.arange(n)
    return np.stack([radius * np.sin(th), radius * (1.0 - np.cos(th))], axis=1)


def test_grip_speed_sq_is_a_lat_over_the_curvature_of_an_arc() -> None:
    from envs.control import grip_speed_sq

    r, dth, a_lat = 6.0, 0.05, 8.0
    path = _arc(r, dth, 40)
    # a regular polygon on the circle: turn dth over a chord 2 r sin(dth / 2)
    kappa = dth / (2.0 * r * math.sin(dth / 2.0))
    got = grip_speed_sq(path, a_lat)
    assert got.shape == (40,)
    np.testing.assert_allclose(got[1:-1], a_lat / kappa, rtol=1e-12)
    assert np.isinf(got[0]) and np.isinf(got[-1])  # the ends have no curvature
    batched = grip_speed_sq(np.stack([path, path[::-1]]), a_lat)
    assert batched.shape == (2, 40)
    np.testing.assert_allclose(batched[:, 1:-1], a_lat / kappa, rtol=1e-12)
    straight = np.stack([np.linspace(0.0, 30.0, 20), np.zeros(20)], axis=1)
    assert np.isinf(grip_speed_sq(straight, a_lat)).all()


def test_the_env_limit_and_the_planner_profile_read_the_one_grip_speed() -> None:
    """On an arc the grip speed is the same everywhere, so the planner's profile is it
    (braking cannot lower a constant limit), and the env's limit from the first point,
    braking b over the one segment before the first curved point, is its square plus 2 b ds."""
    from envs.control import curve_speed_limit
    from envs.state import Ego
    from planners.driving.bounds import grip_speed_profile

    r, dth = 6.0, 0.05
    path = _arc(r, dth, 40)
    ec = DEFAULT_CONFIG.ego
    a_lat = ec.max_lateral_accel_mps2
    v2 = a_lat * 2.0 * r * math.sin(dth / 2.0) / dth
    ds = 2.0 * r * math.sin(dth / 2.0)
    s, v = grip_speed_profile(path, path[0], 10.0, DEFAULT_CONFIG)
    np.testing.assert_allclose(s, 10.0 + ds * np.arange(40), rtol=1e-12)
    np.testing.assert_allclose(v[1:-1], math.sqrt(v2), rtol=1e-9)
    ego = np.zeros((1, len(Ego)))
    ego[0, Ego.X], ego[0, Ego.Y] = path[0]
    brake = 3.0
    lim = curve_speed_limit(ego, path, ec, brake, grip_fraction=0.5)
    np.testing.assert_allclose(lim, [math.sqrt(0.5 * v2 + 2.0 * brake * ds)], rtol=1e-12)


# --- the version rule -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("version", "expected"),
    [("1.2.5+g12", ("1", "2")), ("1.2", ("1", "2")), ("0+unknown", ("0",)),
     ("0.1.0+gabc.dirty", ("0", "1"))],
)  # fmt: skip
def test_major_minor(version: str, expected: tuple[str, ...]) -> None:
    from calibration.store import major_minor

    assert major_minor(version) == expected


def test_major_minor_is_defined_once() -> None:
    defs = [f"{p.relative_to(ROOT)}:{n.lineno}" for p in _library_files()
            for n in ast.walk(ast.parse(p.read_text(), str(p)))
            if isinstance(n, ast.FunctionDef) and n.name.lstrip("_") == "major_minor"]  # fmt: skip
    assert len(defs) == 1 and defs[0].startswith("calibration/store.py:"), defs
