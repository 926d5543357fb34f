"""The baselines' episode pool: rounds of episodes on the round's weights."""

from __future__ import annotations

import pytest
import torch

from hyplan.learning.episode_pool import EpisodePool, checkpoint_due


class _Echo:
    """A job that returns its task and the weight it was given."""

    def setup(self) -> None:
        self.calls = 0

    def __call__(self, weights, task):
        self.calls += 1
        return task, float(weights["w"])


def test_next_round_takes_at_most_workers_episodes_before_stop_with_a_copy_of_the_weights():
    w = {"w": torch.tensor(1.0)}
    with EpisodePool(_Echo(), workers=3) as pool:
        eps, res, share = pool.next_round(w, 5, 7, task=lambda e: (e, "x"))
        assert eps == [5, 6] and res == [((5, "x"), 1.0), ((6, "x"), 1.0)] and share >= 0.0
        eps, res, _ = pool.next_round(w, 0, 10)
        assert eps == [0, 1, 2] and [r[0] for r in res] == [0, 1, 2]
        with pytest.raises(ValueError, match="at most 3"):
            pool.round(w, [0, 1, 2, 3])


def test_checkpoint_due_when_a_round_passes_a_multiple():
    assert checkpoint_due(8, 10, 5) and checkpoint_due(9, 11, 5)
    assert not checkpoint_due(10, 12, 5) and not checkpoint_due(6, 9, 5)
    assert [checkpoint_due(e, e + 1, 1) for e in range(3)] == [True] * 3
