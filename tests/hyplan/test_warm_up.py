"""The JIT compiles before the first timed decision (issue 9): run_scenes warms the agent."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from dataclasses import replace

from envs import Simulator, parse_scene_id
from hyplan.agents import run_episode, warm_up
from hyplan.agents.despot import DespotAgent, DespotAgentConfig
from planners.search import DespotConfig

SCRIPT = textwrap.dedent("""
    import json, sys
    from dataclasses import replace
    from numba.core.registry import CPUDispatcher
    import hyplan.agents.loop as loop
    from envs import Simulator, parse_scene_id
    from hyplan.agents import run_scenes
    from hyplan.agents.despot import DespotAgent, DespotAgentConfig
    from planners.search import DespotConfig

    if "--no-warm-up" in sys.argv:  # the contrast: then the first decision compiles
        loop.warm_up = lambda *a: None

    def kernels_loaded():
        # numba kernels compiled or loaded from the cache so far, over every module
        return sum(len(d.overloads) for m in list(sys.modules.values())
                   for d in list(vars(m).values()) if isinstance(d, CPUDispatcher))

    cfg = replace(DespotAgentConfig(), search=DespotConfig(num_scenarios=8, max_trials=3,
                                                           time_budget_s=1.0))
    agent = DespotAgent("isdespotp", cfg)
    pts, before, new = [], [], []
    orig = agent.act
    def act(obs):
        n = kernels_loaded()
        dec = orig(obs)
        before.append(n)
        new.append(kernels_loaded() - n)
        pts.append(dec.planner.stats["PT"])
        return dec
    agent.act = act
    run_scenes([parse_scene_id("S1/test/0853")], agent, Simulator())
    print(json.dumps({"pt": pts, "before": before, "new": new}))
""")


def test_no_kernel_compiles_inside_the_first_decision_of_a_fresh_process() -> None:
    """run_scenes warms the agent up: in a fresh process, the numba kernels of the first
    decision are compiled (or loaded from the cache) before it is timed (counted, not
    timed: a PT comparison with the median failed under load). Without the warm-up the
    first decision loads 16 kernels (checked by hand with ``--no-warm-up``). Measured:
    the second decision still loads ``planners.path.costmap.distance_kernel`` (the warm-up's
    pedestrian decision does not reach it), so only the first is asserted."""
    import json

    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                         timeout=600, check=True)  # fmt: skip
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert len(got["pt"]) > 10
    assert got["before"][0] > 0
    assert got["new"][0] == 0, got["new"][:5]


def test_warm_up_leaves_the_episodes_unchanged() -> None:
    # A trial-limited search (no time budget in play), so both runs must match exactly.
    sim = Simulator()
    sc = parse_scene_id("S3/test/0853")
    cfg = replace(DespotAgentConfig(), search=DespotConfig(num_scenarios=8, max_trials=3,
                                                           time_budget_s=30.0))  # fmt: skip

    def actions(warm: bool) -> tuple[list[int], float]:
        agent = DespotAgent("isdespotp", cfg)
        if warm:
            warm_up(agent, sc, sim)
            assert agent.decisions == 0
        acts: list[int] = []
        out = run_episode(sim, sc, agent, max_steps=10, seed=3,
                          on_step=lambda rec, dec: acts.append(int(dec.acc)))  # fmt: skip
        return acts, out.ret

    assert actions(True) == actions(False)
