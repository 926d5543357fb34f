"""The step kernel's shortcuts change no result.

``step_kernel`` computes box radii and axes once instead of per pair and keeps the ego's
motion and static events of the last few distinct rows; both must be exact: the overlap
rule against the plain separating-axis formula it replaced, and a batch whose rows share
ego states against the same rows stepped one call each (no shared work), bit for bit.
"""

from __future__ import annotations

import math

import numpy as np

from envs import Simulator, scene
from envs._kernels import _overlap, step_kernel
from envs.state import Exo


def _overlap_plain(ax, ay, ayaw, al, aw, bx, by, byaw, bl, bw) -> bool:
    """The kernel's former overlap test, every term computed in place."""
    dx, dy = bx - ax, by - ay
    ra = 0.5 * math.hypot(al, aw)
    rb = 0.5 * math.hypot(bl, bw)
    if dx * dx + dy * dy > (ra + rb) * (ra + rb):
        return False
    ca, sa = math.cos(ayaw), math.sin(ayaw)
    cb, sb = math.cos(byaw), math.sin(byaw)
    hla, hwa, hlb, hwb = 0.5 * al, 0.5 * aw, 0.5 * bl, 0.5 * bw
    uu = abs(ca * cb + sa * sb)
    un = abs(-ca * sb + sa * cb)
    nu = abs(-sa * cb + ca * sb)
    nn = abs(sa * sb + ca * cb)
    if abs(dx * ca + dy * sa) > hla + hlb * uu + hwb * un:
        return False
    if abs(-dx * sa + dy * ca) > hwa + hlb * nu + hwb * nn:
        return False
    if abs(dx * cb + dy * sb) > hlb + hla * uu + hwa * nu:
        return False
    return not abs(-dx * sb + dy * cb) > hwb + hla * un + hwa * nn


def test_overlap_matches_plain_formula_on_random_and_touching_boxes() -> None:
    rng = np.random.default_rng(0)
    cases = []
    for _ in range(4000):
        al, aw, bl, bw = rng.uniform(0.3, 5.0, 4)
        yaw_a, yaw_b = rng.uniform(-math.pi, math.pi, 2)
        bx, by = rng.uniform(-6.0, 6.0, 2)
        cases.append((0.0, 0.0, yaw_a, al, aw, bx, by, yaw_b, bl, bw))
    # Touching edges and corners, exact in binary, axis-aligned and rotated by pi / 2.
    for gap in (-0.5, 0.0, 0.5):
        cases.append((0.0, 0.0, 0.0, 4.0, 2.0, 3.0 + gap, 0.0, 0.0, 2.0, 2.0))
        cases.append((0.0, 0.0, 0.0, 4.0, 2.0, 0.0, 2.0 + gap, 0.0, 2.0, 2.0))
        cases.append((0.0, 0.0, 0.0, 4.0, 2.0, 3.0 + gap, 2.0 + gap, 0.0, 2.0, 2.0))
        cases.append((1.0, -1.0, math.pi / 2, 4.0, 2.0, 1.0, 2.0 + gap, 0.0, 2.0, 2.0))
    hits = 0
    for c in cases:
        got = bool(_overlap(*c))
        assert got == _overlap_plain(*c), c
        hits += got
    assert 0 < hits < len(cases)


def _step(ego, exo, st, done, accel, steer, time_s, acc, sim):
    b, n, x = exo.shape
    ns = sim.config.timing.substeps
    outs = [np.zeros((b, ns, ego.shape[1])), np.zeros((b, n, ns, x)), np.zeros(b, np.int64)]
    outs += [np.zeros(b, bool) for _ in range(4)] + [np.zeros(b)]
    rest = [np.zeros_like(ego), np.zeros_like(exo), np.zeros(b)]
    rest += [np.zeros(b, bool) for _ in range(3)] + [np.zeros((b, 6))]
    step_kernel(
        ego, exo, st.obstacles, st.obstacle_present, st.roads, st.road_present, st.goal, done,
        accel, steer, sim._params, *outs, time_s, acc, sim._rparams, *rest,
    )  # fmt: skip
    return outs + rest


def test_rows_sharing_an_ego_step_as_if_alone() -> None:
    sim = Simulator()
    rng = np.random.default_rng(1)
    for fam in ("S1", "S3", "S7", "S9"):
        one = sim.reset([scene(fam, "test", 200)])
        # A few distinct ego rows (two differ only in the sign of a zero yaw) and commands
        # (signed zero steering among them), repeated nearby in the batch as in a tree node.
        base = np.repeat(one.ego, 5, axis=0)
        base[:, 0] += np.array([0.0, 0.0, 20.0, 35.0, 50.0]) + rng.uniform(-2.0, 0.0)
        base[:, 2] = [0.0, -0.0, 0.0, 0.2, -0.1]
        base[:, 3] = [5.0, 5.0, 0.0, 13.89, 8.0]
        combos = np.stack(
            [rng.integers(0, 5, 30), rng.integers(0, 4, 30), rng.integers(0, 3, 30)], axis=1
        )
        rows = np.repeat(combos, 3, axis=0)
        for w in range(0, len(rows), 6):
            rows[w : w + 6] = rng.permutation(rows[w : w + 6])
        k = len(rows)
        st = one.particles(k)
        ego = base[rows[:, 0]]
        steer = np.array([0.0, -0.0, 0.05, -0.3])[rows[:, 1]]
        acc = rows[:, 2]
        accel = sim._accel[acc]
        exo = st.exo.copy()
        exo[:, 0, Exo.X] = ego[:, 0] + rng.uniform(-6.0, 8.0, k)
        exo[:, 0, Exo.Y] = ego[:, 1] + rng.uniform(-3.0, 3.0, k)
        exo[:, 0, Exo.YAW] = rng.uniform(-math.pi, math.pi, k)
        exo[:, 0, Exo.PRESENT] = 1.0
        done = rng.random(k) < 0.1
        time_s = rng.uniform(0.0, 25.0, k)
        batch = _step(ego, exo, st, done, accel, steer, time_s, acc, sim)
        assert batch[3].any()  # some crashes
        for i in range(k):
            s = slice(i, i + 1)
            alone = _step(ego[s], exo[s], st, done[s], accel[s], steer[s], time_s[s], acc[s], sim)
            for got, want in zip(batch, alone, strict=True):
                assert got[s].tobytes() == want.tobytes()
