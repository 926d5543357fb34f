"""The calibration targets: the realised GAE (lambda-return) targets of each decision.

The paper forms the normalised errors "with respect to the GAE" (Sec. III-B): the value
target of step ``t`` is ``G^lambda_t = A^GAE_t + V_t``, the lambda-return

    G^lambda_t = r_t + gamma ((1 - lambda) V_{t+1} + lambda G^lambda_{t+1}),

with ``G^lambda_T = 0`` past the episode's last step (a crash or the goal ends it; a
timeout is read the same way, as the Monte-Carlo returns of the acceptance measures do).
``lambda = 1`` gives the discounted return, ``lambda = 0`` the one-step TD target.
"""

from __future__ import annotations

import numpy as np

__all__ = ["lambda_returns", "rewards_from_returns"]


def rewards_from_returns(returns: np.ndarray, gamma: float) -> np.ndarray:
    """``r_t = G_t - gamma G_{t+1}`` (``G_T = 0``) of an episode's discounted returns ``[T]``."""
    g = np.asarray(returns, np.float64).reshape(-1)
    nxt = np.append(g[1:], 0.0)
    return g - gamma * nxt


def lambda_returns(
    rewards: np.ndarray, values: np.ndarray, gamma: float, lam: float
) -> np.ndarray:
    """``G^lambda_t`` ``[T]`` of one episode's rewards ``[T]`` and values ``V_t`` ``[T]``."""
    r = np.asarray(rewards, np.float64).reshape(-1)
    v = np.asarray(values, np.float64).reshape(-1)
    if r.shape != v.shape:
        raise ValueError(f"rewards {r.shape} and values {v.shape} differ in length")
    if not (0.0 < gamma <= 1.0 and 0.0 <= lam <= 1.0):
        raise ValueError(f"need gamma in (0, 1] and lambda in [0, 1], got {gamma}, {lam}")
    out = np.empty_like(r)
    g_next, v_next = 0.0, 0.0
    for t in range(r.size - 1, -1, -1):
        g_next = r[t] + gamma * ((1.0 - lam) * v_next + lam * g_next)
        out[t] = g_next
        v_next = v[t]
    return out
