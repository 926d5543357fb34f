"""The Tiger POMDP (Kaelbling et al. 1998) as a ``planners.model.DespotModel``, with its
exact finite-horizon solution, to test the IS-DESPOT* search against numbers.

A tiger sits behind the left or the right door. Listening costs 1 and reports the tiger's
side correctly with probability 0.85; opening the tiger's door costs 100, the other door
earns 10. Two variants: opening ends the episode (``reset_on_open=False``), or the tiger is
re-placed uniformly at random and the game goes on (the classic version). The problem is
finite-horizon: values count ``horizon`` decisions, so a belief node at depth d has
``horizon - d`` decisions left, and the bound callbacks are exact (0) at the horizon.

An optional proposal (``proposal_accuracy``) samples listening outcomes with another
accuracy and returns the p/q factors, to exercise IS-DESPOT's importance weights.
:func:`sampled_tree_value` enumerates the whole sampled tree, the value a converged search
must prove.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planners.model import BoundQuery, ScenarioBatch, StepBatch
from planners.search import DespotConfig

LISTEN, OPEN_LEFT, OPEN_RIGHT = 0, 1, 2
TIGER_LEFT, TIGER_RIGHT = 0, 1
OBS_LEFT, OBS_RIGHT, OBS_NONE = 0, 1, 2


@dataclass(frozen=True)
class TigerParams:
    """Tiger problem parameters (rewards per decision, probabilities, horizon)."""

    listen_reward: float = -1.0
    correct_reward: float = 10.0
    wrong_reward: float = -100.0
    accuracy: float = 0.85
    discount: float = 0.95
    horizon: int = 4
    reset_on_open: bool = False
    prior_left: float = 0.5
    # Accuracy under which listening outcomes are sampled (None: the true accuracy).
    proposal_accuracy: float | None = None


class TigerModel:
    """Tiger as a vectorised DESPOT model; a state is the tiger's side ([K] int64)."""

    num_actions: int = 3
    # Uniform 0: is the listening report correct; uniform 1: the tiger's side after a reset.
    num_random: int = 2

    def __init__(self, params: TigerParams | None = None) -> None:
        self.params = params or TigerParams()

    @property
    def fallback_lower(self) -> float:
        p = self.params
        return min(p.wrong_reward, p.listen_reward) / (1.0 - p.discount)

    def sample_scenarios(self, num_scenarios: int, rng: np.random.Generator) -> ScenarioBatch:
        states = np.where(rng.random(num_scenarios) < self.params.prior_left, TIGER_LEFT, 1)
        return ScenarioBatch(states=states.astype(np.int64), weights=np.ones(num_scenarios))

    def step(
        self, states: np.ndarray, actions: np.ndarray, uniforms: np.ndarray, depth: int
    ) -> StepBatch:
        p = self.params
        listen = actions == LISTEN
        acc_q = p.accuracy if p.proposal_accuracy is None else p.proposal_accuracy
        correct = uniforms[:, 0] < acc_q
        heard = np.where(correct, states, 1 - states)
        importance = np.where(
            listen,
            np.where(correct, p.accuracy / acc_q, (1.0 - p.accuracy) / (1.0 - acc_q)),
            1.0,
        )
        opened_tiger = ((actions == OPEN_LEFT) & (states == TIGER_LEFT)) | (
            (actions == OPEN_RIGHT) & (states == TIGER_RIGHT)
        )
        rewards = np.where(
            listen, p.listen_reward, np.where(opened_tiger, p.wrong_reward, p.correct_reward)
        )
        reset_side = np.where(uniforms[:, 1] < p.prior_left, TIGER_LEFT, TIGER_RIGHT)
        next_states = np.where(listen, states, reset_side).astype(np.int64)
        terminal = ~listen if not p.reset_on_open else np.zeros(states.shape[0], dtype=bool)
        obs = np.where(listen, heard, OBS_NONE).astype(np.int64)
        return StepBatch(
            next_states=next_states,
            rewards=rewards.astype(np.float64),
            terminal=terminal,
            obs_keys=obs,
            importance=None if p.proposal_accuracy is None else importance,
        )

    def _steps_left(self, query: BoundQuery) -> np.ndarray:
        return np.maximum(self.params.horizon - query.depth, 0).astype(np.float64)

    def _annuity(self, steps: np.ndarray) -> np.ndarray:
        """Sum of gamma**k for k < steps."""
        g = self.params.discount
        return (1.0 - g**steps) / (1.0 - g)

    def lower_bound(self, query: BoundQuery) -> np.ndarray:
        """Value of "listen until the horizon", a valid lower bound ([m])."""
        return self.params.listen_reward * self._annuity(self._steps_left(query))

    def upper_bound(self, query: BoundQuery) -> np.ndarray:
        """The correct door's reward at every decision left (or once if opening ends it)."""
        p = self.params
        left = self._steps_left(query)
        if p.reset_on_open:
            return p.correct_reward * self._annuity(left)
        return np.where(left > 0, p.correct_reward, 0.0)


def tiger_optimal(params: TigerParams) -> tuple[float, np.ndarray]:
    """Exact finite-horizon value iteration over the Tiger belief P(tiger left).

    Recurses over the (finite) tree of reachable beliefs: with h decisions left,
    V_h(p) = max_a Q_h(p, a), V_0 = 0.

    Returns:
        (V*(b0), Q*(b0, .)) for the prior belief, the latter ``[3]`` in action order.
    """
    g = params.discount
    acc = params.accuracy

    def q_values(p_left: float, h: int) -> np.ndarray:
        p_obs_left = p_left * acc + (1.0 - p_left) * (1.0 - acc)
        post_if_left = p_left * acc / p_obs_left
        post_if_right = p_left * (1.0 - acc) / (1.0 - p_obs_left)
        listen = params.listen_reward + g * (
            p_obs_left * value(post_if_left, h - 1)
            + (1.0 - p_obs_left) * value(post_if_right, h - 1)
        )
        after_open = value(params.prior_left, h - 1) if params.reset_on_open else 0.0
        open_left = (
            p_left * params.wrong_reward + (1.0 - p_left) * params.correct_reward + g * after_open
        )
        open_right = (
            p_left * params.correct_reward + (1.0 - p_left) * params.wrong_reward + g * after_open
        )
        return np.array([listen, open_left, open_right])

    def value(p_left: float, h: int) -> float:
        return 0.0 if h == 0 else float(q_values(p_left, h).max())

    q = q_values(params.prior_left, params.horizon)
    return float(q.max()), q


def sampled_tree_value(
    model: TigerModel, config: DespotConfig, seed: int, leaf_value: float = 0.0
) -> float:
    """Slow reference: the optimal value on the sampled scenarios, by full enumeration.

    Draws the scenarios and their random streams exactly as the search does, expands every
    reachable node above the depth cap with plain Python recursion (one action at a time)
    and takes the max over actions at every node; a node at the cap is worth
    ``leaf_value`` (its lower bound: the search sets U := L there). This is the DESPOT value
    the search must reach when its bounds are valid and it runs to convergence.
    """
    rng = np.random.default_rng(seed)
    batch = model.sample_scenarios(config.num_scenarios, rng)
    k = batch.states.shape[0]
    uniforms = rng.random((k, config.max_depth, model.num_random))
    weights = batch.weights / batch.weights.sum()

    def value(ids: np.ndarray, states: np.ndarray, w: np.ndarray, depth: int) -> float:
        if depth == config.max_depth:
            return leaf_value
        best = -np.inf
        for a in range(model.num_actions):
            out = model.step(states, np.full(ids.size, a), uniforms[ids, depth], depth)
            ratio = np.ones(ids.size) if out.importance is None else out.importance
            w_next = w * ratio
            if config.normalize_importance:
                w_next = w_next * w.sum() / w_next.sum()
            q = float(np.sum(w_next * out.rewards)) / w.sum()
            alive = ~out.terminal
            for key in np.unique(out.obs_keys[alive]):
                sel = alive & (out.obs_keys == key)
                child = value(ids[sel], out.next_states[sel], w_next[sel], depth + 1)
                q += config.discount * w_next[sel].sum() / w.sum() * child
            best = max(best, q)
        return best

    return value(np.arange(k), batch.states, weights, 0)
