"""Solve your own POMDP with the generic IS-DESPOT* search: RockSample(4, 4).

RockSample (Smith and Simmons 2004): a rover on a 4 x 4 grid knows where four rocks are but
not which are worth sampling. It can move, sample the rock under it (+10 if good, -10 if
bad, after which the rock is bad), check a rock with a noisy sensor whose accuracy falls
with distance, and leave the map to the east (+10, the episode ends).

The search (``planners.search.search``) knows nothing of driving. It needs:

1. a model with ``num_actions``, ``num_random``, ``fallback_lower``, ``sample_scenarios``
   (K scenarios drawn from the current belief) and ``step`` (all scenarios of one
   expansion stepped at once, arrays in, arrays out; the protocol is
   ``planners.model.DespotModel``);
2. two bound callbacks, each called with *all* new belief nodes of an expansion at once
   (one ``planners.model.BoundQuery``), returning one value per node.

Run it:

    python examples/rocksample.py                # 10 episodes, K = 200, 100 trials a step
    python examples/rocksample.py --episodes 1 --scenarios 32 --trials 20   # seconds

It prints the mean discounted return (RockSample(4, 4)'s optimum is about 18; leaving at
once is worth 10 * 0.95**3 = 8.6) and one episode's actions.
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np

from planners.model import BoundQuery, ScenarioBatch, StepBatch
from planners.search import DespotConfig, TreeStorage, search

SIZE = 4
START = (0, 2)
ROCKS = np.array([(3, 1), (2, 1), (1, 3), (1, 0)])  # (x, y) of each rock
HALF_EFFICIENCY_M = 20.0  # sensor: P(correct) = (1 + 2**(-d / d0)) / 2
GAMMA = 0.95
NORTH, SOUTH, EAST, WEST, SAMPLE = range(5)
CHECK = 5  # actions 5..8: check rock 0..3
NUM_ACTIONS = CHECK + len(ROCKS)
OBS_NONE, OBS_GOOD, OBS_BAD = 0, 1, 2
# (dx, dy) of each action; 0 for the actions that do not move.
DX = np.array([0, 0, 1, -1] + [0] * (NUM_ACTIONS - 4))
DY = np.array([1, -1, 0, 0] + [0] * (NUM_ACTIONS - 4))
ALL_ROCK_SETS = np.array(list(range(2 ** len(ROCKS))))  # bit i set: rock i is good


def sensor_accuracy(dist: np.ndarray | float) -> np.ndarray | float:
    """P(a check reports the rock's true quality) at distance ``dist``."""
    return 0.5 * (1.0 + 2.0 ** (-np.asarray(dist) / HALF_EFFICIENCY_M))


def action_name(a: int) -> str:
    return ["north", "south", "east", "west", "sample"][a] if a < CHECK else f"check {a - CHECK}"


class RockSample:
    """The model. A scenario's state is one row ``[x, y, rocks]`` (int64), ``rocks`` a
    bit mask of the good rocks; the rover's position is known, so the belief is a
    distribution over the 16 masks (``belief``), updated by Bayes' rule outside the search.
    """

    num_actions = NUM_ACTIONS
    num_random = 1  # one uniform per scenario and step: the check's sensor noise
    fallback_lower = -100.0 / (1.0 - GAMMA)  # replaces a non-finite lower bound

    def __init__(self) -> None:
        self.position = np.array(START)
        self.belief = np.full(len(ALL_ROCK_SETS), 1.0 / len(ALL_ROCK_SETS))

    def sample_scenarios(self, num_scenarios: int, rng: np.random.Generator) -> ScenarioBatch:
        rocks = rng.choice(ALL_ROCK_SETS, size=num_scenarios, p=self.belief)
        states = np.column_stack([np.broadcast_to(self.position, (num_scenarios, 2)), rocks])
        # Weights b(s)/q(s): 1 because we sample from the belief itself. An importance
        # sampler (IS-DESPOT) would draw from another q and return the ratios here.
        return ScenarioBatch(states=states.astype(np.int64), weights=np.ones(num_scenarios))

    def step(self, states: np.ndarray, actions: np.ndarray, uniforms: np.ndarray,
             depth: int) -> StepBatch:
        """Step n scenarios at once, each with its own action (vectorised, no loop)."""
        x, y, rocks = states[:, 0], states[:, 1], states[:, 2]
        is_move = actions < SAMPLE
        tx, ty = x + DX[actions], y + DY[actions]
        # Moves: leaving to the east ends the episode with +10; bumping into another wall
        # costs 100 and leaves the rover where it was.
        exited = is_move & (tx >= SIZE)
        wall = is_move & ~exited & ((tx < 0) | (ty < 0) | (ty >= SIZE))
        reward = np.where(exited, 10.0, np.where(wall, -100.0, 0.0))
        nx, ny = np.where(wall | exited, x, tx), np.where(wall | exited, y, ty)
        # Sample the rock under the rover (-100 where there is none); it is bad afterwards.
        here = (ROCKS[None, :, 0] == x[:, None]) & (ROCKS[None, :, 1] == y[:, None])  # [n, R]
        rock = here.argmax(axis=1)
        good = (rocks >> rock) & 1 == 1
        sampled = (actions == SAMPLE) & here.any(axis=1)
        reward = np.where(sampled, np.where(good, 10.0, -10.0), reward)
        reward = np.where((actions == SAMPLE) & ~sampled, -100.0, reward)
        nrocks = np.where(sampled, rocks & ~(1 << rock), rocks)
        # Check rock i: a noisy report, its noise taken from this scenario's uniform.
        check = actions >= CHECK
        i = np.clip(actions - CHECK, 0, len(ROCKS) - 1)
        p_correct = sensor_accuracy(np.hypot(ROCKS[i, 0] - x, ROCKS[i, 1] - y))
        truth = (rocks >> i) & 1 == 1
        heard_good = np.where(uniforms[:, 0] < p_correct, truth, ~truth)
        # Scenarios of one node and action with the same observation key share a child
        # belief node (the rover's position is known, so the report alone tells them apart).
        obs = np.where(check, np.where(heard_good, OBS_GOOD, OBS_BAD), OBS_NONE)
        return StepBatch(next_states=np.column_stack([nx, ny, nrocks]).astype(np.int64),
                         rewards=reward, terminal=exited, obs_keys=obs.astype(np.int64))


# --- the bound callbacks --------------------------------------------------------------
# Both get one BoundQuery for all m new nodes of an expansion: the scenarios' states,
# grouped by node (node_of_scenario), with their weights. They return [m] local values.

def _per_node(query: BoundQuery, per_scenario: np.ndarray) -> np.ndarray:
    """The weighted mean of a per-scenario value over each node's scenarios."""
    m = query.num_nodes
    w = query.weights
    total = np.bincount(query.node_of_scenario, weights=w * per_scenario, minlength=m)
    return total / np.maximum(np.bincount(query.node_of_scenario, weights=w, minlength=m), 1e-300)


def lower_bound(query: BoundQuery) -> np.ndarray:
    """Value of a policy that works in every scenario: drive east and leave."""
    steps = SIZE - query.states[:, 0]  # the last move earns the +10
    return _per_node(query, 10.0 * GAMMA ** (steps - 1.0))


def upper_bound(query: BoundQuery) -> np.ndarray:
    """What an all-knowing rover could at most collect: every good rock at the discounted
    time it takes to reach it, plus leaving (a scenario's hindsight bound, averaged)."""
    x, y, rocks = query.states[:, 0], query.states[:, 1], query.states[:, 2]
    dist = np.abs(ROCKS[None, :, 0] - x[:, None]) + np.abs(ROCKS[None, :, 1] - y[:, None])
    good = (rocks[:, None] >> np.arange(len(ROCKS))) & 1
    value = (good * 10.0 * GAMMA ** dist).sum(axis=1) + 10.0 * GAMMA ** (SIZE - x - 1.0)
    return _per_node(query, value)


# --- the belief update and an episode ---------------------------------------------------

def update_belief(model: RockSample, action: int, obs: int) -> None:
    """Bayes' rule over the 16 rock masks after one real step."""
    x, y = model.position
    if action >= CHECK:
        i = action - CHECK
        p_correct = sensor_accuracy(np.hypot(*(ROCKS[i] - (x, y))))
        good = (ALL_ROCK_SETS >> i) & 1 == 1
        likelihood = np.where(good == (obs == OBS_GOOD), p_correct, 1.0 - p_correct)
        model.belief = model.belief * likelihood
    elif action == SAMPLE:
        here = np.flatnonzero((ROCKS[:, 0] == x) & (ROCKS[:, 1] == y))
        if here.size:  # the sampled rock is bad from now on: move its mass there
            bit = 1 << int(here[0])
            moved = np.zeros_like(model.belief)
            np.add.at(moved, ALL_ROCK_SETS & ~bit, model.belief)
            model.belief = moved
    model.belief = model.belief / model.belief.sum()


def run_episode(config: DespotConfig, seed: int, max_steps: int = 60) -> tuple[float, list[str]]:
    """One episode against a hidden rock set; returns the discounted return and actions."""
    rng = np.random.default_rng(seed)
    model = RockSample()
    truth = np.array([[*START, rng.integers(len(ALL_ROCK_SETS))]], np.int64)
    storage = TreeStorage.for_config(config, model.num_actions)  # allocated once, reused
    ret, taken = 0.0, []
    for t in range(max_steps):
        result = search(model, lower_bound, upper_bound, config,
                        np.random.default_rng([seed, t]), storage=storage)
        a = result.action
        out = model.step(truth, np.array([a]), rng.random((1, model.num_random)), depth=0)
        ret += GAMMA ** t * float(out.rewards[0])
        taken.append(action_name(a))
        if out.terminal[0]:
            break
        update_belief(model, a, int(out.obs_keys[0]))
        truth = out.next_states
        model.position = truth[0, :2].copy()
    return ret, taken


def main(argv: list[str] | None = None) -> float:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--scenarios", type=int, default=200, help="K")
    p.add_argument("--trials", type=int, default=100, help="trial cap per search")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    # A trial cap and a budget that never binds: the same seed gives the same tree.
    config = DespotConfig(num_scenarios=args.scenarios, max_depth=30, discount=GAMMA,
                          time_budget_s=60.0, max_trials=args.trials, target_gap=0.01)
    returns = []
    for ep in range(args.episodes):
        ret, actions = run_episode(config, seed=args.seed + ep)
        returns.append(ret)
        if ep == 0:
            print("episode 0:", compact(actions))
    mean = float(np.mean(returns))
    print(f"{args.episodes} episodes, K = {args.scenarios}: mean discounted return {mean:.2f} "
          f"(leave at once: {10 * GAMMA ** 3:.2f}; optimum about 18)")
    return mean


def compact(actions: list[str]) -> str:
    """``east, east, check 1`` -> ``east x2, check 1``."""
    runs = [(a, len(list(g))) for a, g in itertools.groupby(actions)]
    return ", ".join(a if n == 1 else f"{a} x{n}" for a, n in runs)


if __name__ == "__main__":
    main()
