"""The one roll-up of an episode's events (hyplan.recording.outcome), against a truth table
written out by hand, and the per-episode mean over decisions with a pedestrian visible."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from hyplan.recording.outcome import FLAG_NAMES, roll_up, roll_up_events, visible_mean

# (crash, near_miss, goal, timeout, off_road seen) -> (counted flags, label), by hand
TRUTH = {
    (1, 1, 1, 1, 1): ((1, 0, 0, 0, 1), "crash"),
    (1, 0, 1, 0, 0): ((1, 0, 0, 0, 0), "crash"),  # goal touched in the crash step
    (0, 1, 1, 0, 0): ((0, 1, 1, 0, 0), "goal"),
    (0, 1, 1, 1, 0): ((0, 1, 1, 0, 0), "goal"),  # a goal is not a timeout
    (0, 0, 0, 1, 0): ((0, 0, 0, 1, 0), "timeout"),
    (0, 1, 0, 1, 1): ((0, 1, 0, 1, 1), "timeout"),
    (0, 0, 0, 0, 1): ((0, 0, 0, 0, 1), "off_road"),
    (0, 1, 0, 0, 0): ((0, 1, 0, 0, 0), "other"),
    (0, 0, 0, 0, 0): ((0, 0, 0, 0, 0), "other"),
}


@pytest.mark.parametrize("seen", list(TRUTH))
def test_roll_up_against_the_hand_table(seen):
    flags, label = TRUTH[seen]
    out = roll_up(*map(bool, seen))
    assert tuple(int(v) for v in out.as_dict().values()) == flags
    assert out.label == label
    assert out.fail == bool(flags[0] or flags[1])


def test_every_combination_keeps_the_rules():
    for seen in itertools.product((False, True), repeat=5):
        out = roll_up(*seen)
        crash = seen[0]
        assert out.crash == crash and out.off_road == seen[4]
        assert not (crash and (out.near_miss or out.goal or out.timeout))
        assert not (out.goal and out.timeout)


def test_roll_up_events_takes_per_step_arrays_and_missing_flags():
    events = {"crash": np.array([0, 0, 1], bool), "goal": np.array([0, 1, 0], bool),
              "near_miss": np.zeros(3, bool)}
    out = roll_up_events(events)
    assert out.crash and not out.goal and not out.timeout and out.label == "crash"
    assert tuple(out.as_dict()) == FLAG_NAMES


def test_visible_mean_by_hand():
    # visible decisions 2 and 4 (values 30 and 50); NaN values skipped; none visible: NaN
    assert visible_mean([10, 30, 20, 50], [False, True, False, True]) == 40.0
    assert visible_mean([10, np.nan, 20, 50], [True, True, False, False]) == 10.0
    assert math.isnan(visible_mean([10, 20], [False, False]))
    assert math.isnan(visible_mean([], []))
    with pytest.raises(ValueError, match="3 values for 2 decisions"):
        visible_mean([1, 2, 3], [True, False])


def test_the_flags_and_the_near_miss_rule_are_the_simulators():
    """The simulator's events are the outcome's flags, and its per-step near-miss rule
    (:func:`envs.sim.counted_near_miss`) is the roll-up's on every pair."""
    from envs.sim import EVENT_NAMES, counted_near_miss

    assert EVENT_NAMES == FLAG_NAMES
    for crash, near in itertools.product((False, True), repeat=2):
        assert roll_up(crash=crash, near_miss=near).near_miss == counted_near_miss(crash, near)
