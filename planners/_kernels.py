"""Compiled (numba) twins of the driving model's hot numpy functions.

Each kernel computes exactly what its numpy reference in :mod:`planners.driving_model`
computes (``tests/planners/test_kernels.py`` holds them equal); the reference stays as the
readable definition.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from envs.state import Ego, Exo

_EX, _EY, _EYAW, _ESPEED = int(Ego.X), int(Ego.Y), int(Ego.YAW), int(Ego.SPEED)
_XX, _XY, _XVX, _XVY = int(Exo.X), int(Exo.Y), int(Exo.VX), int(Exo.VY)
_XLEN, _XWID, _XPRESENT = int(Exo.LENGTH), int(Exo.WIDTH), int(Exo.PRESENT)


@njit(cache=True)
def collision_step_kernel(ego, exo, ego_length, ego_width, horizon_s, dt_s):
    """First decision (1-based) of a constant-velocity collision, inf if none.

    Same rule as ``DrivingModel._collision_step``: pedestrians closing in on the ego, the
    footprints' Minkowski sum, the slab test over ``[0, horizon_s]``.
    ``ego``: ``[n, len(Ego)]``; ``exo``: ``[n, N, len(Exo)]``; returns ``[n]``.
    """
    n = ego.shape[0]
    out = np.full(n, np.inf)
    for i in range(n):
        c, s = math.cos(ego[i, _EYAW]), math.sin(ego[i, _EYAW])
        v = ego[i, _ESPEED]
        for j in range(exo.shape[1]):
            o = exo[i, j]
            if o[_XPRESENT] <= 0.5:
                continue
            dx, dy = o[_XX] - ego[i, _EX], o[_XY] - ego[i, _EY]
            px, py = dx * c + dy * s, -dx * s + dy * c
            vx = o[_XVX] * c + o[_XVY] * s - v
            vy = -o[_XVX] * s + o[_XVY] * c
            if not px * vx + py * vy < 0.0:
                continue
            t_lo, t_hi = 0.0, horizon_s
            for p, vel, half in (
                (px, vx, 0.5 * (ego_length + o[_XLEN])),
                (py, vy, 0.5 * (ego_width + o[_XWID])),
            ):
                if abs(vel) < 1e-9:
                    if abs(p) > half:
                        t_lo, t_hi = np.inf, -np.inf
                    continue
                t1, t2 = (-half - p) / vel, (half - p) / vel
                t_lo = max(t_lo, min(t1, t2))
                t_hi = min(t_hi, max(t1, t2))
            if t_lo <= t_hi:
                k = max(math.ceil(t_lo / dt_s - 1e-9), 1.0)
                out[i] = min(out[i], k)
    return out


_MIX = np.uint64(0x9E3779B97F4A7C15)
_ABSENT = np.int64(np.iinfo(np.int64).min // 2)


@njit(cache=True)
def obs_keys_kernel(ego_speed, exo_xy, exo_present, speed_bin, position_bin):
    """The same hash as ``driving_model.obs_keys`` (speed bin, then x and y cell per agent)."""
    n, m = exo_xy.shape[0], exo_xy.shape[1]
    out = np.empty(n, dtype=np.uint64)
    shift = np.uint64(29)
    for i in range(n):
        h = np.uint64(0)
        h = (h ^ np.uint64(np.int64(math.floor(ego_speed[i] / speed_bin)))) * _MIX
        h ^= h >> shift
        for j in range(m):
            for d in range(2):
                if exo_present[i, j]:
                    cell = np.int64(math.floor(exo_xy[i, j, d] / position_bin))
                else:
                    cell = _ABSENT
                h = (h ^ np.uint64(cell)) * _MIX
                h ^= h >> shift
        out[i] = h
    return out.view(np.int64)
