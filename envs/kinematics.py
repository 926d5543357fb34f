"""Vectorised motion of the ego (kinematic bicycle) and the exo agents over one decision.

Paper Section II: the transition uses the bicycle kinematics model (Kong et al. 2015) and
exo agents move to their goal in straight lines. A decision of 0.25 s is integrated in
0.05 s substeps; instead of a Python loop over substeps, each function returns the states
after every substep at once (``[B, S, ...]``), so collisions can be checked at every substep
with a single vectorised call.
"""

from __future__ import annotations

import numpy as np

from envs.config import EgoConfig
from envs.state import Ego, Exo, Phase


def bicycle_substeps(
    ego: np.ndarray,
    accel_mps2: np.ndarray,
    steer_rad: np.ndarray,
    dt_s: float,
    substeps: int,
    cfg: EgoConfig,
) -> np.ndarray:
    """Integrate the kinematic bicycle model (centre of gravity reference, Kong et al. 2015)
    with a grip limit.

    ``beta = atan(l_r / L * tan(delta))``, ``x' = v cos(psi + beta)``, ``y' = v sin(psi + beta)``,
    ``psi' = v / l_r * sin(beta)``, ``v' = a`` with ``v`` clipped to ``[0, v_max]``. The path
    curvature is ``kappa = sin(beta) / l_r`` and the lateral acceleration ``v^2 kappa``; the
    grip limit (``cfg.max_lateral_accel_mps2``, REFERENCE.md 1 "Grip") caps the curvature the
    car achieves in a substep at ``a_lat_max / v_hi^2``, ``v_hi`` the substep's highest speed,
    and ``beta`` follows (``sin(beta) = l_r kappa``): a car too fast for its steering runs
    wide. The speed is piecewise linear and integrated exactly; over a substep the position
    moves along the chord of the arc (length ``ds * sinc(dpsi / 2)``, direction
    ``psi_mid + beta``), which is exact for constant speed and steering.

    Args:
        ego: ``[B, len(Ego)]`` at the start of the decision.
        accel_mps2: ``[B]`` longitudinal acceleration.
        steer_rad: ``[B]`` front-wheel angle, assumed already within bounds; the state's
            STEER column keeps this command.
    Returns:
        ``[B, substeps, len(Ego)]``: the state after each substep.
    """
    b = ego.shape[0]
    k = np.arange(1, substeps + 1, dtype=np.float64)
    v0 = ego[:, Ego.SPEED, None]
    a = accel_mps2[:, None]
    # Speed is clipped to [0, v_max]; the distance covered in [0, t] with the clipped
    # profile is the integral of a linear ramp that saturates at time t_sat.
    v_lim = np.where(a >= 0.0, cfg.max_speed_mps, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_sat = np.where(a != 0.0, (v_lim - v0) / a, np.inf)
    t_sat = np.maximum(t_sat, 0.0)
    t = k[None, :] * dt_s
    t_ramp = np.minimum(t, t_sat)
    dist = (
        v0 * t_ramp
        + 0.5 * a * t_ramp**2
        + np.maximum(t - t_sat, 0.0) * np.where(np.isfinite(t_sat), v_lim, 0.0)
    )
    speed = np.clip(v0 + a * t, 0.0, cfg.max_speed_mps)
    dist_prev = np.concatenate([np.zeros((b, 1)), dist[:, :-1]], axis=1)
    ds = dist - dist_prev

    beta_cmd = np.arctan(cfg.rear_to_cg_m / cfg.wheelbase_m * np.tan(steer_rad))[:, None]
    kappa_cmd = np.sin(beta_cmd) / cfg.rear_to_cg_m  # [B, 1] 1/m
    # The speed is monotone within a substep: its highest value is at one end.
    v_start = np.clip(v0 + a * (t - dt_s), 0.0, cfg.max_speed_mps)
    v_hi = np.maximum(v_start, speed)  # [B, S]
    with np.errstate(divide="ignore"):
        kappa_max = cfg.max_lateral_accel_mps2 / (v_hi * v_hi)
    limited = np.abs(kappa_cmd) > kappa_max
    kappa = np.where(limited, np.copysign(kappa_max, kappa_cmd), kappa_cmd)
    beta = np.where(limited, np.arcsin(np.clip(cfg.rear_to_cg_m * kappa, -1.0, 1.0)), beta_cmd)
    dyaw = kappa * ds
    yaw = ego[:, Ego.YAW, None] + np.cumsum(dyaw, axis=1)
    yaw_mid = yaw - 0.5 * dyaw
    chord = ds * np.sinc(dyaw / (2.0 * np.pi))
    x = ego[:, Ego.X, None] + np.cumsum(chord * np.cos(yaw_mid + beta), axis=1)
    y = ego[:, Ego.Y, None] + np.cumsum(chord * np.sin(yaw_mid + beta), axis=1)

    out = np.empty((b, substeps, len(Ego)))
    out[..., Ego.X] = x
    out[..., Ego.Y] = y
    out[..., Ego.YAW] = yaw
    out[..., Ego.SPEED] = speed
    out[..., Ego.STEER] = steer_rad[:, None]
    out[..., Ego.S] = ego[:, Ego.S, None] + dist
    return out


def exo_substeps(
    exo: np.ndarray, ego_s_start: np.ndarray, dt_s: float, substeps: int
) -> np.ndarray:
    """Move the exo agents over one decision with the trigger-then-cross behaviour.

    An agent in phase PRE moves with its pre velocity; at the start of each substep it
    checks the trigger ``ALONG - s_ego < TRIGGER_GAP`` (REFERENCE.md section 1) and, once
    triggered, crosses at CROSS_SPEED until CROSS_LEFT is used up, then stops (DONE). The
    trigger substep is found for all agents at once, and the position after ``k`` substeps
    follows in closed form from the number of pre and crossing substeps.

    Args:
        exo: ``[B, N, len(Exo)]`` at the start of the decision.
        ego_s_start: ``[B, substeps]`` ego distance travelled at the start of each substep.
    Returns:
        ``[B, N, substeps, len(Exo)]``: the states after each substep.
    """
    j = np.arange(substeps, dtype=np.float64)  # substep index; the check uses its start state
    phase = exo[..., Exo.PHASE]
    pre = (phase == Phase.PRE) & (exo[..., Exo.PRESENT] > 0.5)
    pre_step = exo[..., Exo.PRE_SPEED] * dt_s  # [B, N] m per substep
    along_j = exo[..., Exo.ALONG, None] - pre_step[..., None] * j  # [B, N, S]
    trig = pre[..., None] & (along_j - ego_s_start[:, None, :] < exo[..., Exo.TRIGGER_GAP, None])
    first = np.where(trig.any(axis=-1), trig.argmax(axis=-1), substeps)  # [B, N]
    first = np.where(pre, first, 0)  # crossing / done agents have no pre substeps

    k = np.arange(1, substeps + 1, dtype=np.float64)  # substeps done
    n_pre = np.minimum(k, first[..., None])  # [B, N, S]
    n_cross = k - n_pre
    crossing = (phase == Phase.CROSS)[..., None] | (pre[..., None] & (n_cross > 0))
    walked = np.where(
        crossing,
        np.minimum(
            exo[..., Exo.CROSS_SPEED, None] * dt_s * n_cross, exo[..., Exo.CROSS_LEFT, None]
        ),
        0.0,
    )
    out = np.repeat(exo[..., None, :], substeps, axis=-2)
    pre_d = pre_step[..., None] * n_pre * pre[..., None]
    out[..., Exo.X] += exo[..., Exo.PRE_DX, None] * pre_d + exo[..., Exo.CROSS_DX, None] * walked
    out[..., Exo.Y] += exo[..., Exo.PRE_DY, None] * pre_d + exo[..., Exo.CROSS_DY, None] * walked
    out[..., Exo.ALONG] -= pre_d
    left = exo[..., Exo.CROSS_LEFT, None] - walked
    out[..., Exo.CROSS_LEFT] = left
    done_now = crossing & (left <= 1e-9)
    moving_cross = crossing & ~done_now
    still_pre = pre[..., None] & ~crossing
    out[..., Exo.PHASE] = np.where(
        done_now, Phase.DONE, np.where(crossing, Phase.CROSS, out[..., Exo.PHASE])
    )
    speed = np.where(
        moving_cross,
        exo[..., Exo.CROSS_SPEED, None],
        np.where(still_pre, exo[..., Exo.PRE_SPEED, None], 0.0),
    )
    dx = np.where(crossing, exo[..., Exo.CROSS_DX, None], exo[..., Exo.PRE_DX, None])
    dy = np.where(crossing, exo[..., Exo.CROSS_DY, None], exo[..., Exo.PRE_DY, None])
    out[..., Exo.SPEED] = speed
    out[..., Exo.VX] = speed * dx
    out[..., Exo.VY] = speed * dy
    # Boxes face their direction of motion; a standing agent keeps its heading.
    moving = speed > 0.0
    out[..., Exo.YAW] = np.where(moving, np.arctan2(dy, dx), out[..., Exo.YAW])
    return out
