"""Property-based fuzz: random actions never give NaN, infinite or silent off-road states."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from envs import BENCHMARK_FAMILIES, DEFAULT_CONFIG, Ego, Exo, Simulator, scene
from envs.geometry import points_in_boxes

MAX_STEER = DEFAULT_CONFIG.ego.max_steer_rad


@settings(max_examples=40, deadline=None)
@given(
    family=st.sampled_from([*BENCHMARK_FAMILIES, "S1C"]),
    index=st.integers(0, 1287),
    actions=st.lists(
        st.tuples(st.integers(0, 2), st.floats(-MAX_STEER, MAX_STEER)), min_size=1, max_size=60
    ),
)
def test_random_actions_keep_the_state_finite_and_flag_off_road(family, index, actions) -> None:
    sim = Simulator()
    state = sim.reset([scene(family, "test", index)])
    for acc, steer in actions:
        res = sim.step(state, np.array([acc]), np.array([steer]))
        state = res.state
        assert np.isfinite(state.ego).all()
        exo = state.exo[state.exo[..., Exo.PRESENT] > 0.5]
        assert np.isfinite(exo[:, [Exo.X, Exo.Y, Exo.YAW, Exo.SPEED]]).all()
        assert 0.0 <= state.ego[0, Ego.SPEED] <= DEFAULT_CONFIG.ego.max_speed_mps
        on_road = points_in_boxes(state.ego[0, [Ego.X, Ego.Y]], state.roads[0])[
            state.road_present[0]
        ].any()
        if not on_road:
            assert res.events["off_road"][0] or (state.done[0] and not res.events["goal"][0])
        if state.done[0]:
            assert (
                res.terminated[0] or res.truncated[0] or not any(v[0] for v in res.events.values())
            )
            break
