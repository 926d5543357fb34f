"""Server-side tests of the replay viewer: loading, timeline, filters, the belief tree (its
collapse rule, node values and marks), the legend, panels per episode kind, playback."""

from __future__ import annotations

import html
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import viewer
from hyplan.recording import DEFAULT_EGO_SIZE_M
from tests.viewer.conftest import (
    DT_S,
    EGO_SIZE_M,
    EGO_SPEED_MPS,
    N_TREE_NODES,
    TREE_PARENT,
    step_image,
    tree_for,
)
from viewer import geometry as geo
from viewer import scene_view as sv
from viewer import tree_view as tv
from viewer.app import NO_EPISODE, ViewerApp
from viewer.catalog import Catalog
from viewer.tree_view import COLOR_MODES


@pytest.fixture()
def app(goal_file: Path, free_port: int) -> Iterator[ViewerApp]:
    a = viewer.serve(goal_file, port=free_port)
    yield a
    a.stop()


@pytest.fixture()
def run_app(run_dir: Path, free_port: int) -> Iterator[ViewerApp]:
    a = viewer.serve(run_dir, port=free_port)
    yield a
    a.stop()


def _shown_image(app: ViewerApp) -> np.ndarray:
    return app.image_handle.image[::3, ::3]  # undo the 3x nearest-neighbour upscale


def test_loads_a_100_step_episode_and_loads_it_again(app: ViewerApp) -> None:
    """Loaded, and loaded again from its path (its time is recorded, not asserted: a
    wall-clock limit fails on a loaded machine)."""
    assert app.n_steps == 100
    entry = app.entry
    assert entry is not None
    app.set_step(7)
    assert app.step == 7
    assert app.load(entry.path)
    print(f"100-step load: {app.last_load_s * 1e3:.1f} ms")
    assert app.n_steps == 100 and app.step == 0 and app.last_load_s > 0


def test_serve_binds_localhost_and_reports_the_port_it_got(goal_file: Path,
                                                           free_port: int) -> None:
    first = viewer.serve(goal_file, port=free_port)
    try:
        second = viewer.serve(goal_file, port=first.port)  # taken: viser moves on
        try:
            assert first.host == second.host == "127.0.0.1"
            assert second.port != first.port and second.requested_port == first.port
            assert second.port == second.server.get_port()
            assert second.url == f"http://127.0.0.1:{second.port}/"
        finally:
            second.stop()
    finally:
        first.stop()


def test_ego_has_the_recorded_size_and_the_scene_panel_its_parameters(
        run_app: ViewerApp) -> None:
    run_app.filter_method.value = "HyPlan"
    run_app.filter_outcome.value = "goal"
    ego = run_app.ego_handle
    assert ego is not None
    np.testing.assert_allclose(ego.dimensions[:2], EGO_SIZE_M)
    text = run_app.scene_markdown.content
    assert "`S1/test/0000` · ego 4 x 2 m" in text
    assert "| ped_speed_mps | 1.2 |" in text and "| crossing_distance_m | 30.75 |" in text
    assert "| parked_along_m | 110 |" in text
    # A file whose layout has no ego size (a training recording) gets envs' default ego.
    run_app.filter_method.value = "IS-DESPOTp"
    run_app.filter_outcome.value = "all"
    ego = run_app.ego_handle
    assert ego is not None and run_app.n_steps == 40
    np.testing.assert_allclose(ego.dimensions[:2], DEFAULT_EGO_SIZE_M)
    assert "records no scene parameters" in run_app.scene_markdown.content


def test_slider_moves_ego_and_changes_image(app: ViewerApp) -> None:
    ego = app.ego_handle
    assert ego is not None
    np.testing.assert_allclose(ego.position[:2], (0.0, -1.75), atol=1e-6)
    np.testing.assert_array_equal(_shown_image(app), step_image(0))
    app.slider.value = 30  # what the browser's slider does
    assert app.step == 30
    np.testing.assert_allclose(ego.position[:2], (EGO_SPEED_MPS * DT_S * 30, -1.75), atol=1e-5)
    np.testing.assert_allclose(ego.wxyz, (1.0, 0.0, 0.0, 0.0), atol=1e-6)
    np.testing.assert_array_equal(_shown_image(app), step_image(30))
    assert "**Step 30 / 99**" in app.step_markdown.content
    # The visibility fan rides on the ego node; the pedestrian is drawn faded when hidden.
    assert app.scene_handle("fan") is not None
    ped = app.exo_handles[0]
    assert ped.visible and ped.opacity == pytest.approx(1.0)  # step 30: visible
    app.slider.value = 45
    assert ped.opacity < 1.0  # step 45: occluded
    assert app.scene_handle("sight") is None
    assert app.scene_handle("plan") is not None and app.scene_handle("pred") is not None


def test_step_buttons_and_events_text(app: ViewerApp) -> None:
    app.next_button.value = True  # a click, as viser delivers it
    app.next_button.value = True
    assert app.step == 2
    app.back_button.value = True
    assert app.step == 1
    app.set_step(50)
    assert "**near_miss**" in app.step_markdown.content
    app.set_step(99)
    assert "**goal**" in app.step_markdown.content
    app.set_step(1000)  # clamped
    assert app.step == 99


def test_tree_node_selection_shows_bounds_weight_and_count(app: ViewerApp) -> None:
    app.set_step(7)
    assert app.tree is not None and app.tree_drawing is not None
    assert app.tree_drawing.n == N_TREE_NODES
    app.node_input.value = 13  # what the browser's number input does
    expected = tree_for(7, confidence=True)
    text = app.node_markdown.content
    assert "**Node 13** of 15 (depth 4)" in text
    for field in ("L", "U", "weight", "n_scenarios"):
        value = float(np.float32(expected[field][13]))
        assert f"| {field} | {value:.3g} |" in text
    fields = app.select_node(6)
    assert fields is not None
    assert fields["pruned"] is True and fields["n_scenarios"] == 16
    assert fields["gap U-L"] == pytest.approx(1 / 3, abs=1e-5)
    # A click ray straight down onto node 9 selects node 9.
    target = app.tree_positions[9]
    node = app.node_at_ray(np.array([target[0], target[1], 50.0]), np.array([0.0, 0.0, -1.0]))
    assert node == 9
    # The selection survives a step change when the new tree has the node.
    app.set_step(8)
    assert app.selected_node == 6
    assert app.scene_handle("tree_chosen") is not None
    assert app.scene_handle("tree_pruned") is not None
    assert app.scene_handle("tree_blocked") is not None
    assert app.scene_handle("tree_confidence") is not None
    app.tree_color.value = COLOR_MODES[1]  # colour by value instead of the bound gap
    assert app.scene_handle("tree_nodes") is not None and app.selected_node == 6
    app.tree_color.value = COLOR_MODES[2]  # by confidence phi
    assert app.scene_handle("tree_nodes") is not None and app.selected_node == 6


def test_node_values_show_hyplan_confidence_arrays(app: ViewerApp) -> None:
    app.set_step(3)
    fields = app.select_node(12)
    assert fields is not None
    expected = tree_for(3, confidence=True)
    low, up, phi = float(expected["L_tr"][12]), float(expected["U"][12]), 0.9
    assert fields["closed_by_confidence"] is True
    assert fields["L"] == pytest.approx((1 - phi) * low + phi * up, abs=1e-6)
    # The bounds first, then HyPlan's values, in the panel's fixed order.
    assert list(fields)[:8] == ["L", "U", "gap U-L", "L_tr", "phi", "mu_cal", "sd_cal",
                                "closed_by_confidence"]
    text = app.node_markdown.content
    assert "**Node 12** of 15 (depth 3)" in text
    assert f"| L | {(1 - phi) * low + phi * up:.3g} |" in text
    assert f"| L_tr (hand-made lower bound) | {low:.3g} |" in text
    assert "| phi (learner's confidence) | 0.9 |" in text
    assert f"| mu_cal (critic's calibrated mean) | {up - 0.05:.3g} |" in text
    assert "| sd_cal (critic's calibrated std) | 0.22 |" in text
    assert "| closed_by_confidence (closed by the confidence blend) | True |" in text
    assert "no children (a leaf)" in text
    # A node the critic did not evaluate: NaN phi reads as such, not as a number.
    app.select_node(5)
    text = app.node_markdown.content
    assert "| phi (learner's confidence) | — (not evaluated) |" in text
    assert "| closed_by_confidence (closed by the confidence blend) | False |" in text


def test_isdespotp_tree_shows_no_confidence_rows(run_app: ViewerApp) -> None:
    run_app.filter_method.value = "IS-DESPOTp"
    run_app.set_step(4)
    fields = run_app.select_node(12)
    assert fields is not None and "phi" not in fields and "L_tr" not in fields
    text = run_app.node_markdown.content
    assert "| L |" in text and "phi" not in text and "L_tr" not in text
    assert run_app.scene_handle("tree_confidence") is None  # nothing to mark


def test_collapse_rule_draws_heaviest_children_above_the_depth_limit() -> None:
    tree = tree_for(0, confidence=True)

    def drawn(**kw: object) -> list[int]:
        return tv.plan_drawing(tree, **kw).nodes.tolist()  # type: ignore[arg-type]

    # Depth limit 3: node 10 (depth 3) shows only its chosen child 13, not 14.
    full = tv.plan_drawing(tree, open_depth=3, max_children=4)
    assert full.nodes.tolist() == [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13]
    assert full.n_hidden[full.row(10)] == 1 and full.n_children[full.row(10)] == 2
    assert full.layout.n == 14 and full.layout.depth.max() == 4
    # Depth limit 1, two children: the root's heaviest (2, 3), plus the chosen path.
    assert drawn(open_depth=1, max_children=2) == [0, 1, 2, 3, 4, 10, 13]
    assert drawn(open_depth=1, max_children=1) == [0, 1, 2, 4, 10, 13]
    # Depth limit 0: the chosen path alone.
    assert drawn(open_depth=0) == [0, 1, 4, 10, 13]
    # An expanded node shows all its children; a collapsed one only the chosen child.
    assert drawn(open_depth=1, max_children=2, expanded={2, 10}) == [0, 1, 2, 3, 4, 6, 7,
                                                                       10, 13, 14]
    assert drawn(open_depth=3, collapsed={1}) == [0, 1, 2, 3, 4, 6, 7, 8, 9, 10, 11, 12, 13]
    assert tv.ancestors(TREE_PARENT, 13) == [10, 4, 1, 0]


def test_app_draws_the_collapsed_tree_and_expands_on_click(app: ViewerApp) -> None:
    app.set_step(2)
    drawing = app.tree_drawing
    assert drawing is not None
    # Default limits (depth 3, 4 children): all but node 14, which is not drawn at all.
    assert tv.DEFAULT_OPEN_DEPTH == 3 and drawing.m == N_TREE_NODES - 1
    assert np.isnan(app.tree_positions[14]).all()
    assert app.scene_handle("tree_collapsed") is not None  # node 10's chevron
    assert "14 of 15 nodes drawn" in app.tree_stats_markdown.content
    app.open_depth.value = 1
    app.max_children.value = 2
    drawing = app.tree_drawing
    assert drawing is not None and drawing.nodes.tolist() == [0, 1, 2, 3, 4, 10, 13]
    # A click on node 3 (its children hidden) selects and expands it; viser names the
    # clicked instance, a row of the drawn nodes.
    app._on_tree_click(SimpleNamespace(instance_index=drawing.row(3),  # type: ignore[arg-type]
                                       ray_origin=(0.0, 0.0, 50.0),
                                       ray_direction=(0.0, 0.0, -1.0)))
    drawing = app.tree_drawing
    assert drawing is not None and app.selected_node == 3
    assert drawing.nodes.tolist() == [0, 1, 2, 3, 4, 8, 9, 10, 13]
    assert "2 children" in app.node_markdown.content
    # Choosing a hidden node in the number input reveals it (its ancestors open).
    app.node_input.value = 14
    drawing = app.tree_drawing
    assert drawing is not None and drawing.row(14) is not None and app.selected_node == 14
    assert np.isfinite(app.tree_positions[14]).all()
    # Collapsing node 10 hides 14 again and moves the selection up to 10.
    app.collapse_node(10)
    assert app.tree_drawing is not None and app.tree_drawing.row(14) is None
    assert app.selected_node == 10
    app.reset_tree_view()
    assert app.tree_drawing is not None
    assert app.tree_drawing.nodes.tolist() == [0, 1, 2, 3, 4, 10, 13]


def test_legend_lists_every_colour_and_mark(app: ViewerApp) -> None:
    entries = app.legend_entries()
    labels = [e.label for e in entries]
    colours = {e.rgb for e in entries}
    for rgb in (sv.EGO_RGB, sv.EXO_RGB, sv.EXO_HIDDEN_RGB, sv.ROUTE_RGB, sv.GOAL_RGB,
                sv.PLAN_RGB, sv.PRED_RGB, sv.SIGHT_RGB, sv.FAN_RGB, tv.EDGE_RGB, tv.CHOSEN_RGB,
                tv.PRUNED_RGB, tv.BLOCKED_RGB, tv.CONFIDENCE_RGB, tv.COLLAPSED_RGB,
                tv.SELECTED_RGB, *(geo.KIND_STYLE[k][0] for k in ("ROAD", "SIDEWALK",
                                                                  "OBSTACLE"))):
        assert rgb in colours, rgb
    assert {"road", "sidewalk", "obstacle", "ego vehicle", "chosen action path",
            "selected node"} <= set(labels)
    marks = {e.label: e.mark for e in entries}
    assert marks["pruned (gap closed, not expanded)"] == "cross"
    assert marks["blocked"] == "square"
    assert marks["closed by confidence: L = (1-phi) L_tr + phi U closed the gap"] == "diamond"
    assert marks["has hidden children: click the node to expand"] == "chevron"
    page = app.legend_html.content
    for e in entries:
        assert html.escape(e.label) in page
    assert "bound gap U-L, small (blue)" in page
    app.tree_color.value = COLOR_MODES[2]
    assert "confidence phi, 0 (blue)" in app.legend_html.content


def test_reactive_episode_shows_no_tree_or_image_panel(app: ViewerApp,
                                                       reactive_file: Path) -> None:
    assert app.tree_folder.visible and app.image_folder.visible
    assert app.scene_handle("tree_label") is not None
    assert app.load(reactive_file) and app.n_steps == 20
    app.set_step(5)
    assert not app.tree_folder.visible and not app.image_folder.visible
    assert app.tree is None and app.tree_drawing is None
    assert app.scene_handle("tree_nodes") is None and app.scene_handle("tree_label") is None
    assert all(e.group == "scene" for e in app.legend_entries())
    assert "Belief tree" not in app.legend_html.content
    assert app.scene_handle("plan") is None  # no planned path either
    assert not any("path" in e.label for e in app.legend_entries())  # nor in the legend
    # Back to the HyPlan episode: the panels return.
    entry = app.catalog.entries[0]
    assert app.load(entry)
    assert app.tree_folder.visible and app.image_folder.visible
    assert any(e.group == "tree" for e in app.legend_entries())
    assert any(e.label == "planned ego path" for e in app.legend_entries())


def test_camera_frames_the_scene_in_the_canvas() -> None:
    view = ((150.0, -20.0, 0.0), 300.0, 60.0)
    tan_half = np.tan(0.5 * sv.DEFAULT_FOV_RAD)
    for aspect in (0.6, 1.0, 2.5):
        x, y, z = sv.camera_position(view, aspect)
        assert x == 150.0 and y < -20.0
        assert 2 * z * tan_half * aspect >= 300.0  # the width fits
        assert 2 * z * tan_half >= 60.0  # and the height


def test_play_advances_in_background_and_pause_stops(app: ViewerApp) -> None:
    """The player thread moves the step; once pause() returns no step is taken (a tick
    checks the flag under the app's lock). Waits, never a time limit: a slow machine only
    makes the pause check weaker, never false."""
    app.speed.value = 8.0  # 32 steps/s
    advanced = threading.Event()
    app.slider.on_update(lambda _e: advanced.set() if app.step >= 5 else None)
    app.play()
    assert advanced.wait(timeout=600), "the player thread never advanced"  # a hang guard
    assert app.playing and app.step >= 5
    app.pause()
    stopped_at = app.step
    time.sleep(0.3)
    assert not app.playing and app.step == stopped_at


def test_filters_narrow_the_episode_list(run_app: ViewerApp) -> None:
    labels = run_app.episode_dropdown.options
    assert len(labels) == 3  # two complete episodes and the truncated one
    run_app.filter_method.value = "IS-DESPOTp"
    assert len(run_app.episode_dropdown.options) == 1
    assert run_app.entry is not None and run_app.entry.outcome == "crash"
    assert run_app.n_steps == 40  # the filtered-in episode was loaded
    run_app.filter_method.value = "all"
    run_app.filter_outcome.value = "near miss"
    # The goal episode; its truncated copy too when it kept the near miss of step 50
    # (where the cut falls depends on the chunk sizes).
    files = {label.rsplit(" | ", 1)[1] for label in run_app.episode_dropdown.options}
    assert "HyPlan__S1-test-0000__seed0.mcap" in files
    assert files <= {"HyPlan__S1-test-0000__seed0.mcap", "HyPlan__S1-test-0002__seed2.mcap"}
    run_app.filter_outcome.value = "incomplete"
    (label,) = run_app.episode_dropdown.options
    assert "HyPlan__S1-test-0002__seed2.mcap" in label  # a byte copy: its meta says 0000
    run_app.filter_outcome.value = "timeout"
    assert run_app.episode_dropdown.options == (NO_EPISODE,)
    run_app.filter_outcome.value = "all"
    run_app.filter_scenario.value = "S3"
    assert len(run_app.episode_dropdown.options) == 1


def test_bad_files_are_listed_as_problems_not_fatal(run_app: ViewerApp) -> None:
    text = run_app.problems_markdown.content
    assert "`garbage.mcap` (corrupt)" in text
    assert "`foreign.mcap` (foreign)" in text
    assert "(incomplete)" in text
    # The truncated episode still replays what it recovered.
    run_app.filter_outcome.value = "incomplete"
    assert 0 < run_app.n_steps < 100
    run_app.set_step(run_app.n_steps - 1)
    assert "episode incomplete" in run_app.step_markdown.content
    # Loading a file that is not an episode reports it and keeps the app alive.
    assert not run_app.load(run_app.source / "garbage.mcap")
    assert "Cannot load" in run_app.step_markdown.content


def test_catalog_of_a_missing_path_is_a_problem(tmp_path: Path) -> None:
    cat = Catalog.scan(tmp_path / "nope.mcap")
    assert cat.entries == [] and cat.problems[0].kind == "unreadable"


# --- geometry ---

def test_tree_layout_orders_leaves_depth_first() -> None:
    lay = geo.layout_tree(TREE_PARENT)
    np.testing.assert_array_equal(lay.depth, [0, 1, 1, 1, 2, 2, 2, 2, 2, 2, 3, 3, 3, 4, 4])
    # Leaves in depth-first order: 13, 14, 11, 12, 5, 6, 7, 8, 9.
    leaves = [13, 14, 11, 12, 5, 6, 7, 8, 9]
    np.testing.assert_array_equal(lay.order[leaves], np.arange(9))
    assert lay.order[10] == pytest.approx(0.5)  # between its children 13 and 14
    assert lay.order[0] == pytest.approx(0.5 * (lay.order[1] + lay.order[3]))


def test_tree_layout_survives_damaged_parents() -> None:
    lay = geo.layout_tree(np.array([-1, 0, 5, 2, 99, 2]))  # 2 <-> 5 cycle, 4 out of range
    assert lay.n == 6 and np.isfinite(lay.order).all()
    assert lay.parent[4] == -1


def test_rect_corners_and_meshes() -> None:
    corners = geo.rect_corners(np.array([[1.0, 2.0, np.pi / 2, 4.0, 2.0]]))
    np.testing.assert_allclose(corners[0], [[0, 4], [0, 0], [2, 0], [2, 4]], atol=1e-12)
    v, f = geo.box_mesh(np.tile([0.0, 0.0, 0.0, 1.0, 1.0], (3, 1)), 1.5)
    assert v.shape == (24, 3) and f.shape == (36, 3) and f.max() == 23
    v, f = geo.sector_mesh(50.0, np.pi / 2, 0.0, n_segments=8)
    assert np.linalg.norm(v[1:, :2], axis=1) == pytest.approx(50.0)
    assert (v[1:, 0] >= -1e-9).all()  # only ahead of the ego


def test_colormap_and_normalise() -> None:
    rgb = geo.colormap(geo.normalise(np.array([0.0, 1.0, 2.0, np.nan])))
    np.testing.assert_array_equal(rgb, [[40, 90, 230], [240, 220, 40], [220, 40, 40],
                                        [128, 128, 128]])
    assert geo.kind_name(2, geo.KIND_NAMES_DEFAULT) == "OBSTACLE"
    assert geo.kind_name("parked_car", ()) == "PARKED_CAR"


def test_method_filter_lists_methods_in_the_manifests_order(tmp_path: Path) -> None:
    from viewer.catalog import EpisodeEntry

    def entry(method: str) -> EpisodeEntry:
        return EpisodeEntry(tmp_path / f"{method}.mcap", method, "S1", "S1/test/0000", 0,
                            "goal", False, 10)  # fmt: skip

    names = ["reactive", "zzz-custom", "hyplan", "navppo-train", "isdespotp"]
    # The run order of the manifest (a method listed but not recorded is left out), then
    # the others by name; without a manifest, all by name.
    cat = Catalog(tmp_path, [entry(m) for m in names],
                  method_order=["zzz-custom", "oracle", "isdespotp", "zzz-custom"])
    assert cat.methods == ["zzz-custom", "isdespotp", "hyplan", "navppo-train", "reactive"]
    assert Catalog(tmp_path, [entry(m) for m in names]).methods == sorted(names)


def test_catalog_reads_the_method_order_from_the_run_manifest(tmp_path: Path) -> None:
    from hyplan.recording import RunWriter, episode_filename
    from tests.viewer.conftest import _meta, write_episode

    run = RunWriter(tmp_path / "run", {"methods": ["zeta", "alpha"], "split": "test"})
    for method in ("alpha", "mu", "zeta"):
        write_episode(run.run_dir / episode_filename(method, "S1/test/0000", 0),
                      _meta(method, "S1/test/0000", 0), 3, "goal", planner=False)
    run.close()
    cat = Catalog.scan(run.run_dir)
    assert cat.method_order == ["zeta", "alpha"]
    assert cat.methods == ["zeta", "alpha", "mu"]
    # A manifest that does not read costs the order only: the episodes are all listed.
    (run.run_dir / "manifest.json").write_text("{not json")
    cat = Catalog.scan(run.run_dir)
    assert cat.methods == ["alpha", "mu", "zeta"] and len(cat.entries) == 3


def test_exo_boxes_take_the_recorded_kinds_and_sizes(tmp_path: Path,
                                                     run_app: ViewerApp) -> None:
    """Sizes come from the layout's ``exo_kinds`` (heights by kind name are display only);
    a file that does not record them (the conftest run's) gets the reader's default."""
    from hyplan.recording import read_episode
    from hyplan.recording.schemas import DEFAULT_EXO_KINDS
    from tests.viewer.conftest import LAYOUT, _meta, write_episode

    ped = DEFAULT_EXO_KINDS[0]
    assert len(run_app.exo_handles) == 1
    np.testing.assert_allclose(run_app.exo_handles[0].dimensions,
                               (ped.length_m, ped.width_m, sv.EXO_HEIGHT_M["PEDESTRIAN"]))
    kinds = [("CAR", 3.9, 1.7), ("PEDESTRIAN", 0.5, 0.7)]  # kind 0 is a car in this file
    path = write_episode(tmp_path / "cars.mcap", _meta("m", "S1/test/0000", 0), 4, "goal",
                         layout={**LAYOUT, "exo_kinds": kinds}, planner=False)
    ep = read_episode(path)
    assert sv.exo_box_size(ep, 0) == (3.9, 1.7, sv.EXO_HEIGHT_M["CAR"])
    app = viewer.serve(path, port=run_app.port + 1)
    try:
        np.testing.assert_allclose(app.exo_handles[0].dimensions, (3.9, 1.7, 1.5))
    finally:
        app.stop()


# --------------------------------------------------------------------------- hyplan view


def _view(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    from hyplan.cli import main

    code = main(["view", *args])
    return code, capsys.readouterr().err.strip()


def _one_line(err: str, *needles: str) -> None:
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert err.startswith("hyplan view: error: "), err
    for n in needles:
        assert n in err, (n, err)


def test_view_refuses_a_folder_without_an_episode(tmp_path: Path, run_dir: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """No .mcap, only junk ones, one junk file, or a folder of run folders: one line, exit 1,
    before any server starts."""
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("x")
    code, err = _view(capsys, str(tmp_path / "empty"))
    assert code == 1
    _one_line(err, "no episode files (.mcap) in", "hyplan evaluate")
    junk = tmp_path / "junk"
    junk.mkdir()
    for name in ("garbage.mcap", "foreign.mcap"):
        (junk / name).write_bytes((run_dir / name).read_bytes())
    code, err = _view(capsys, str(junk))
    assert code == 1
    _one_line(err, "no readable episode in", "2 .mcap file(s) skipped", "garbage.mcap: corrupt",
              "foreign.mcap")
    code, err = _view(capsys, str(junk / "garbage.mcap"))
    assert code == 1
    _one_line(err, "garbage.mcap is not a readable HyPlan episode (corrupt")
    runs = tmp_path / "runs"
    (runs / "r1").mkdir(parents=True)
    (runs / "r1" / "ep.mcap").write_bytes(next(run_dir.glob("HyPlan*.mcap")).read_bytes())
    code, err = _view(capsys, str(runs))
    assert code == 1
    _one_line(err, f"in {runs} itself; its run folders: {runs / 'r1'}")


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (["--port", "99999"], ("--port 99999", "0-65535")),
        (["--port", "-1"], ("--port -1", "0-65535")),
        (["--host", "nosuch.invalid"], ("--host nosuch.invalid: cannot resolve it",)),
        (["--host", "192.0.2.1"], ("--host 192.0.2.1: cannot listen on 192.0.2.1",)),
    ],
)
def test_view_refuses_a_bad_port_or_host_at_once(goal_file: Path, args: list[str],
                                                 needles: tuple[str, ...],
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """Refused before viser starts (its server thread died on these and the command hung
    until Ctrl-C); 192.0.2.1 is a documentation address, never this machine's."""
    code, err = _view(capsys, str(goal_file), *args)
    assert code == 2
    _one_line(err, *needles)


def test_serve_raises_instead_of_hanging_on_a_bad_host(goal_file: Path) -> None:
    with pytest.raises(viewer.ViewerError, match=r"nosuch\.invalid"):
        viewer.serve(goal_file, host="nosuch.invalid", port=8080)
    with pytest.raises(viewer.ViewerError, match="0-65535"):
        viewer.serve(goal_file, port=70000)


def test_loopback_addresses() -> None:
    assert viewer.is_loopback(["127.0.0.1"]) and viewer.is_loopback(["::1", "127.0.0.2"])
    assert not viewer.is_loopback(["0.0.0.0"]) and not viewer.is_loopback(["127.0.0.1", "::"])
    assert viewer.check_address("127.0.0.1", 0) == ["127.0.0.1"]


@pytest.mark.parametrize(("host", "warned"), [("0.0.0.0", True), ("127.0.0.1", False)])
def test_view_warns_when_open_beyond_this_machine(
    goal_file: Path, free_port: int, host: str, warned: bool,
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
) -> None:  # fmt: skip
    served: list[ViewerApp] = []

    def serve_once(app: ViewerApp) -> None:  # instead of blocking until Ctrl-C
        served.append(app)
        app.stop()

    monkeypatch.setattr(viewer, "serve_forever", serve_once)
    from hyplan.cli import main

    assert main(["view", str(goal_file), "--host", host, "--port", str(free_port)]) == 0
    out = capsys.readouterr()
    assert len(served) == 1 and served[0].catalog.entries  # the CLI's scan, not a second
    assert f"HyPlan viewer on http://{host}:{served[0].port}/" in out.out
    warning = "warning: listening on 0.0.0.0 (0.0.0.0), beyond this machine"
    assert (warning in out.err) == warned, out.err
    if warned:
        assert "--host 127.0.0.1 keeps it local" in out.err
