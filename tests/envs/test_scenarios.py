"""Scene grids: sizes, the 25:25:50 split, disjointness, ids and errors."""

from __future__ import annotations

import pytest

from envs import (
    BENCHMARK_FAMILIES,
    FAMILIES,
    SPLITS,
    UnknownSceneError,
    parse_scene_id,
    scene,
    scenes,
)
from envs.scenarios import GRIDS, get_family, layout


def test_benchmark_size_and_split_ratio() -> None:
    sizes = {s: sum(FAMILIES[f].split_size(s) for f in BENCHMARK_FAMILIES) for s in SPLITS}
    total = sum(sizes.values())
    assert len(BENCHMARK_FAMILIES) == 9
    assert 22_500 <= total <= 23_500  # "about 23,000 scenes"
    assert total == 23_148
    assert sizes["train"] / total == pytest.approx(0.25, abs=0.005)
    assert sizes["calibration"] / total == pytest.approx(0.25, abs=0.005)
    assert sizes["test"] / total == pytest.approx(0.50, abs=0.005)


def test_splits_are_disjoint_and_cover_the_reference_ranges() -> None:
    pairs = {s: {(v, d) for v in GRIDS[s].speeds_mps for d in GRIDS[s].distances_m} for s in SPLITS}
    assert not pairs["train"] & pairs["calibration"]
    assert not pairs["train"] & pairs["test"]
    assert not pairs["calibration"] & pairs["test"]
    assert min(GRIDS["train"].speeds_mps) == 0.6 and 2.0 in GRIDS["train"].speeds_mps
    assert GRIDS["test"].distances_m[0] == 4.75 and GRIDS["test"].distances_m[-1] == 49.75
    assert GRIDS["calibration"].speeds_mps[:4] == (0.2, 0.3, 0.4, 0.5)


def test_scene_ids_round_trip_and_are_deterministic() -> None:
    sc = parse_scene_id("S3/test/0412")
    assert sc.scene_id == "S3/test/0412"
    assert sc == scene("S3", "test", 412)
    # speed-major: 412 = 8 * 46 + 44 -> speed 0.25 + 0.8, distance 4.75 + 44
    assert sc.ped_speed_mps == pytest.approx(1.05)
    assert sc.crossing_distance_m == pytest.approx(48.75)
    a = [s.scene_id for s in scenes(split="test", limit=5)]
    assert a == [s.scene_id for s in scenes(split="test", limit=5)]
    assert len(a) == 45 and len(set(a)) == 45


@pytest.mark.parametrize("split", ["test", "calibration", "train"])
@pytest.mark.parametrize("n", [5, 8, 15, 29, 100])
def test_limit_is_a_stratified_sample_spanning_both_axes(split: str, n: int) -> None:
    # Evenly spaced indices over the speed-major grid hit only the first and last crossing
    # distances (issue 9); the stratified sample spreads both axes.
    for fam in ("S1", "S3", "S9"):
        grid = get_family(fam).grids[split]
        ss = scenes(fam, split, n)
        assert len(ss) == n == len({s.scene_id for s in ss})
        for vals, axis in (([s.crossing_distance_m for s in ss], grid.distances_m),
                           ([s.ped_speed_mps for s in ss], grid.speeds_mps)):  # fmt: skip
            lo, hi = min(axis), max(axis)
            fifth = (hi - lo) / 5
            assert min(vals) <= lo + fifth + 1e-9 and max(vals) >= hi - fifth - 1e-9
        if n >= 8:  # not only the corners: inner distances appear too
            inner = [s for s in ss if grid.distances_m[0] < s.crossing_distance_m
                     < grid.distances_m[-1]]  # fmt: skip
            assert len(inner) >= n // 2


def test_limit_sample_is_seeded_and_the_whole_split_beyond_its_size() -> None:
    ids = lambda **kw: [s.scene_id for s in scenes(["S1", "S3"], "test", **kw)]  # noqa: E731
    assert ids(limit=7) == ids(limit=7) == ids(limit=7, seed=0)
    assert ids(limit=7, seed=1) == ids(limit=7, seed=1) != ids(limit=7)
    full = [s.scene_id for s in scenes("S3", "test")]
    n = get_family("S3").split_size("test")
    assert [s.scene_id for s in scenes("S3", "test", n)] == full
    assert [s.scene_id for s in scenes("S3", "test", n + 5)] == full


@pytest.mark.parametrize(
    ("sid", "needle"),
    [
        ("S10/test/0001", "allowed: S1, S2"),
        ("S3/dev/0001", "allowed: train, calibration, test"),
        ("S3/test/9999", "allowed 0..1287"),
        ("S3-test-1", "expected FAMILY/SPLIT/INDEX"),
    ],
)
def test_unknown_scene_errors_name_the_allowed_values(sid: str, needle: str) -> None:
    with pytest.raises(UnknownSceneError, match=needle):
        parse_scene_id(sid)


def test_layouts() -> None:
    s9 = layout("S9")
    # 12 m straight, a quarter circle of 6 m, 30 m: the route ends at (18, -36)
    assert s9.goal.tolist() == pytest.approx([18.0, -36.0])
    assert s9.route_yaw[-1] == pytest.approx(-1.5707963)
    s3 = layout("S3")
    assert s3.obstacles.tolist() == [[64.0, 4.0, 0.0, 4.5, 1.8]]  # lateral -4 is left: y = +4
    assert layout("S7").obstacles[0, 1] == -4.0


def test_out_of_range_parameters_name_the_field() -> None:
    import math

    from envs import CTS2Env
    from envs.config import EgoConfig, TimingConfig

    with pytest.raises(ValueError, match="max_steer_rad"):
        EgoConfig(max_steer_rad=math.radians(95))
    with pytest.raises(ValueError, match="substep_dt_s"):
        TimingConfig(decision_dt_s=0.25, substep_dt_s=0.07)
    with pytest.raises(ValueError, match="timeout_s=-1"):
        TimingConfig(timeout_s=-1)
    with pytest.raises(ValueError, match="num_scenes"):
        CTS2Env(num_scenes=0)
    with pytest.raises(UnknownSceneError, match="unknown split"):
        scenes("S1", "validation")


@pytest.mark.parametrize(
    ("field", "value", "needle"),
    [
        ("ped_speed_mps", -1.2, "ped_speed_mps=-1.2"),
        ("ped_speed_mps", 0.0, "ped_speed_mps=0.0"),
        ("ped_speed_mps", float("nan"), "ped_speed_mps=nan: must be finite"),
        ("ped_speed_mps", 100.0, r"ped_speed_mps=100.0: must be finite and in \(0, 10\]"),
        ("crossing_distance_m", -5.0, "crossing_distance_m=-5.0"),
        ("crossing_distance_m", float("nan"), "crossing_distance_m=nan"),
        ("crossing_distance_m", float("inf"), "crossing_distance_m=inf"),
        ("crossing_distance_m", "far", "crossing_distance_m='far': must be a number"),
        ("index", -1, "index=-1"),
        ("family", "S42", "unknown scenario 'S42'"),
        ("split", "dev", "unknown split 'dev'"),
    ],
)
def test_a_custom_scene_with_a_bad_field_names_it(field: str, value: object, needle: str) -> None:
    from dataclasses import replace

    good = scene("S3", "test", 412)
    with pytest.raises(ValueError, match=needle):
        replace(good, **{field: value})


def test_every_benchmark_scene_is_a_valid_scene() -> None:
    # Scene validates on construction: the whole grid (0 m train distances included) passes.
    from envs.scenarios import MAX_PED_SPEED_MPS, Scene

    n = 0
    for fam in FAMILIES:
        for split in SPLITS:
            g = GRIDS[split]
            assert min(g.speeds_mps) > 0 and max(g.speeds_mps) <= MAX_PED_SPEED_MPS
            assert min(g.distances_m) >= 0
            n += len(scenes(fam, split))
    assert n == 2572 * len(FAMILIES)
    assert Scene("S1", "train", 0, 0.6, 0.0).crossing_distance_m == 0.0
