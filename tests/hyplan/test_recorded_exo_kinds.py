"""The exo agent kinds a recording carries (the layout's ``exo_kinds``) and the reader's
fallback for files without them: what the simulator's agents are, so that a replay needs
nothing of ``envs`` (the viewer imports ``hyplan.recording`` alone)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from envs import AgentKind, Exo, Simulator
from envs.scenarios import FAMILIES, parse_scene_id
from hyplan.agents.loop import layout_record
from hyplan.recording import EpisodeWriter, read_episode
from hyplan.recording.schemas import DEFAULT_EXO_KINDS, TOPIC_LAYOUT, ExoKind

META = {"method": "m", "scene_id": "S1/test/0000", "scenario": "S1", "split": "test",
        "seed": 0, "config": {}, "code_version": "test"}
LAYOUT: dict[str, Any] = {"rects": [[0.0, 0.0, 0.0, 10.0, 4.0]], "kinds": ["ROAD"],
                          "route": [[0.0, 0.0], [10.0, 0.0]], "goal": [10.0, 0.0]}


def _episode(path: Path, layout: dict[str, Any], kinds: list[Any]) -> Path:
    with EpisodeWriter(path, META) as w:
        w.write_scene(layout)
        n = len(kinds)
        w.write_step(0.0, {
            "ego": {"x": 0.0, "y": 0.0, "yaw": 0.0, "speed": 1.0, "steer": 0.0},
            "exo": {"x": np.arange(n, dtype=float), "y": np.zeros(n), "yaw": np.zeros(n),
                    "speed": np.zeros(n), "kind": kinds, "present": np.ones(n, bool),
                    "visible": np.ones(n, bool)},
            "action": {"acc": 1, "steer": 0.0}, "reward": {"total": 0.0}, "exec_ms": 1.0})
    return path


def test_recorded_kinds_are_the_simulators_agents_in_every_family() -> None:
    """Each family's reset state: every present agent's kind name and (length, width) are
    the recorded entry of its ``kind`` int; the pedestrian and the car (S1C) both occur."""
    sim = Simulator()
    seen = set()
    for family in FAMILIES:
        scene = parse_scene_id(f"{family}/test/0000")
        table = layout_record(scene, sim)["exo_kinds"]
        exo = sim.reset([scene]).exo[0]
        for row in exo[exo[:, Exo.PRESENT] > 0.5]:
            kind = int(row[Exo.KIND])
            name, length, width = table[kind]
            assert name == AgentKind(kind).name
            assert (length, width) == (row[Exo.LENGTH], row[Exo.WIDTH])
            seen.add(kind)
    assert seen == {int(k) for k in AgentKind}


def test_the_readers_fallback_is_what_the_loop_records() -> None:
    table = layout_record(parse_scene_id("S1/test/0000"), Simulator())["exo_kinds"]
    assert tuple(ExoKind(*entry) for entry in table) == DEFAULT_EXO_KINDS


def test_exo_kinds_round_trip_as_a_layout_field(tmp_path: Path) -> None:
    kinds = [("PEDESTRIAN", 0.5, 0.7), ("CAR", 4.0, 1.6), ("BIKE", 1.8, 0.6)]
    path = _episode(tmp_path / "a.mcap", {**LAYOUT, "exo_kinds": kinds}, [2, 0, 1, 7])
    with open(path, "rb") as f:
        raw = next(json.loads(m.data) for _, _, m in make_reader(f).iter_messages(
            topics=[TOPIC_LAYOUT]))
    assert raw["exo_kinds"] == [{"name": "PEDESTRIAN", "length": 0.5, "width": 0.7},
                                {"name": "CAR", "length": 4.0, "width": 1.6},
                                {"name": "BIKE", "length": 1.8, "width": 0.6}]
    assert "exo_kinds" not in raw["extra"]
    ep = read_episode(path)
    assert ep.exo_kinds == tuple(ExoKind(*k) for k in kinds)
    got = [ep.exo_kind(k) for k in ep.steps.exo_kind[0]]
    # Kind 7 is in no table: its own name and the first kind's size.
    assert got == [ExoKind("BIKE", 1.8, 0.6), ExoKind("PEDESTRIAN", 0.5, 0.7),
                   ExoKind("CAR", 4.0, 1.6), ExoKind("7", 0.5, 0.7)]
    assert ep.exo_kind("car") == ExoKind("CAR", 4.0, 1.6)  # a format 1 file's name
    assert ep.exo_kind(None) == ExoKind("NONE", 0.5, 0.7)  # a padded slot


def test_a_file_without_exo_kinds_reads_the_default(tmp_path: Path) -> None:
    ep = read_episode(_episode(tmp_path / "old.mcap", LAYOUT, [1, 0]))
    assert "exo_kinds" not in json.dumps(ep.layout["extra"])
    assert ep.exo_kinds == DEFAULT_EXO_KINDS
    assert [ep.exo_kind(k) for k in ep.steps.exo_kind[0]] == [DEFAULT_EXO_KINDS[1],
                                                               DEFAULT_EXO_KINDS[0]]


@pytest.mark.parametrize("bad", [[("CAR", 0.0, 1.8)], [("CAR", 4.5, float("nan"))],
                                 [("CAR", 4.5)]])
def test_the_writer_refuses_an_exo_kind_without_a_size(tmp_path: Path, bad: list[Any]) -> None:
    with pytest.raises(ValueError), EpisodeWriter(tmp_path / "bad.mcap", META) as w:
        w.write_scene({**LAYOUT, "exo_kinds": bad})
