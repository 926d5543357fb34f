"""The JIT compiles before the first timed decision (issue 9): run_scenes warms the agent."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from dataclasses import replace

import numpy as np

from envs import Simulator, parse_scene_id
from hyplan.agents import run_episode, warm_up
from hyplan.agents.despot import DespotAgent, DespotAgentConfig
from planners.search import DespotConfig

SCRIPT = textwrap.dedent("""
    import json
    from dataclasses import replace
    from envs import Simulator, parse_scene_id
    from hyplan.agents import run_scenes
    from hyplan.agents.despot import DespotAgent, DespotAgentConfig
    from planners.search import DespotConfig

    cfg = replace(DespotAgentConfig(), search=DespotConfig(num_scenarios=8, max_trials=3,
                                                           time_budget_s=1.0))
    agent = DespotAgent("isdespotp", cfg)
    pts = []
    orig = agent.act
    def act(obs):
        dec = orig(obs)
        pts.append(dec.planner.stats["PT"])
        return dec
    agent.act = act
    run_scenes([parse_scene_id("S1/test/0853")], agent, Simulator())
    print(json.dumps(pts))
""")


def test_first_decision_of_a_fresh_process_is_not_an_outlier() -> None:
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                         timeout=300, check=True)
    import json

    pts = json.loads(out.stdout.strip().splitlines()[-1])
    assert len(pts) > 10
    assert pts[0] < 3 * float(np.median(pts)), pts[:5]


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
