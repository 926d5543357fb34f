"""The reference agents: route following, reactive braking, and the oracle's floor."""

from __future__ import annotations

import math

import numpy as np
import pytest

from envs import DEFAULT_CONFIG, Ego, Simulator, parse_scene_id, pure_pursuit, scenes
from hyplan.agents import make_agent
from hyplan.agents import run_episode as _run


def run_episode(sim, scene, agent: str):
    return _run(sim, scene, make_agent(agent, sim))


def test_pure_pursuit_steers_towards_the_path_and_wraps_angles() -> None:
    ego = np.zeros((3, len(Ego)))
    ego[:, Ego.YAW] = [0.0, 0.0, np.pi - 0.01]  # the last one faces almost -x
    path = np.stack([np.linspace(0, 50, 101), np.full(101, 2.0)], axis=1)
    steer = pure_pursuit(ego, path, DEFAULT_CONFIG.ego)
    assert steer[0] > 0  # path on the left: steer left
    ego[1, Ego.Y] = 4.0
    assert pure_pursuit(ego[1:2], path, DEFAULT_CONFIG.ego)[0] < 0
    # Facing away from the path: a bounded turn, no wrap-around blow-up.
    assert abs(steer[2]) <= DEFAULT_CONFIG.ego.max_steer_rad + 1e-12


def test_reactive_follows_the_s9_turn_to_the_goal() -> None:
    sim = Simulator()
    out = run_episode(sim, parse_scene_id("S9/test/0000"), "reactive")
    assert out.goal and not out.off_road


@pytest.mark.parametrize("agent", ["reactive", "oracle"])
def test_reference_agents_take_the_s9_corner_within_grip(agent: str) -> None:
    # The 6 m corner allows sqrt(8 x 6) = 6.9 m/s; both agents plan with 80 % of the grip,
    # so they slow to at most sqrt(0.8 x 8 x 6) = 6.2 m/s and stay on the route.
    from envs import layout

    sim = Simulator()
    lay = layout("S9")
    speeds, errors = [], []

    def on_step(rec, dec) -> None:
        xy = np.array([rec.ego["x"], rec.ego["y"]])
        errors.append(float(np.hypot(*(lay.route - xy).T).min()))
        if rec.ego["x"] > 12.0 and rec.ego["y"] > -6.0:  # inside the corner's square
            speeds.append(rec.ego["speed"])

    out = _run(sim, parse_scene_id("S9/test/0600"), make_agent(agent, sim), on_step=on_step)
    assert out.goal and not out.crash and not out.off_road
    assert speeds and max(speeds) <= math.sqrt(0.8 * 8.0 * 6.0) + 1e-6
    assert max(errors) < 0.4


def test_oracle_has_no_crash_on_the_corner_and_the_occluded_families() -> None:
    sim = Simulator()
    sample = [s for f in ("S3", "S7", "S8", "S9") for s in scenes(f, "test", limit=6)]
    outs = [run_episode(sim, s, "oracle") for s in sample]
    assert not any(o.crash or o.off_road for o in outs)
    assert all(o.goal for o in outs)


@pytest.mark.parametrize("sid", ["S3/test/0904", "S3/test/1122", "S7/test/0726"])
def test_oracle_avoids_what_the_reactive_agent_hits(sid: str) -> None:
    # Occluded pedestrians that step out from behind the parked car (seen only once past its
    # lateral position, the benchmark's rule): the reactive rule sees them too late, the
    # oracle knows they will come.
    sim = Simulator()
    reactive = run_episode(sim, parse_scene_id(sid), "reactive")
    oracle = run_episode(sim, parse_scene_id(sid), "oracle")
    assert reactive.crash
    assert not oracle.crash and oracle.goal


def test_oracle_is_at_least_as_safe_on_a_sample() -> None:
    sim = Simulator()
    sample = scenes(["S1", "S3", "S6"], "test", limit=4)
    r = [run_episode(sim, s, "reactive") for s in sample]
    o = [run_episode(sim, s, "oracle") for s in sample]
    assert sum(x.crash for x in o) <= sum(x.crash for x in r)
    assert all(x.goal for x in o if not x.crash)


def test_oracle_refuses_to_act_without_the_world_state() -> None:
    from hyplan.agents import AgentObservation
    from hyplan.agents.oracle import OracleAgent

    sim = Simulator()
    st = sim.reset([parse_scene_id("S1/test/0000")])
    o = sim.observe(st)
    obs = AgentObservation("S1", st.ego[0], o.exo_pos[0], o.visible[0],
                           np.zeros((8, 2, 2)), np.zeros((8, 2), bool), 0.0)  # fmt: skip
    with pytest.raises(ValueError, match="privileged"):
        OracleAgent(sim).act(obs)
