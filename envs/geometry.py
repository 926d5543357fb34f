"""Vectorised 2D geometry: oriented boxes, overlap (separating axes), point and segment tests.

All functions broadcast over leading dimensions, so one call checks every
(scene, substep, agent) pair of a decision. Boxes are ``[..., len(Box)]`` arrays.
"""

from __future__ import annotations

import numpy as np

from envs.state import Box


def box_axes(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit heading and left-normal vectors ``[..., 2]`` of ``boxes``."""
    c = np.cos(boxes[..., Box.YAW])
    s = np.sin(boxes[..., Box.YAW])
    return np.stack([c, s], axis=-1), np.stack([-s, c], axis=-1)


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners ``[..., 4, 2]`` in counter-clockwise order (front-left first)."""
    u, n = box_axes(boxes)
    hl = 0.5 * boxes[..., Box.LENGTH, None]
    hw = 0.5 * boxes[..., Box.WIDTH, None]
    c = boxes[..., [Box.X, Box.Y]]
    return np.stack(
        [c + hl * u + hw * n, c - hl * u + hw * n, c - hl * u - hw * n, c + hl * u - hw * n],
        axis=-2,
    )


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether oriented boxes ``a`` and ``b`` intersect (separating axis theorem).

    Two rectangles are disjoint iff one of the four edge normals separates them. Along an
    axis ``k`` the projected half-extent of a box is ``hl |u.k| + hw |n.k|``.

    Args:
        a, b: ``[..., len(Box)]``, broadcastable.
    Returns:
        bool ``[...]``; touching boxes count as overlapping.
    """
    ua, na = box_axes(a)
    ub, nb = box_axes(b)
    d = b[..., [Box.X, Box.Y]] - a[..., [Box.X, Box.Y]]
    hla, hwa = 0.5 * a[..., Box.LENGTH], 0.5 * a[..., Box.WIDTH]
    hlb, hwb = 0.5 * b[..., Box.LENGTH], 0.5 * b[..., Box.WIDTH]

    def dot(p: np.ndarray, q: np.ndarray) -> np.ndarray:
        return p[..., 0] * q[..., 0] + p[..., 1] * q[..., 1]

    uu, un = np.abs(dot(ua, ub)), np.abs(dot(ua, nb))
    nu, nn = np.abs(dot(na, ub)), np.abs(dot(na, nb))
    sep = np.abs(dot(d, ua)) > hla + hlb * uu + hwb * un
    sep |= np.abs(dot(d, na)) > hwa + hlb * nu + hwb * nn
    sep |= np.abs(dot(d, ub)) > hlb + hla * uu + hwa * nu
    sep |= np.abs(dot(d, nb)) > hwb + hla * un + hwa * nn
    return ~sep


def points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Whether ``points [..., 2]`` lie inside (or on) ``boxes [..., len(Box)]``."""
    u, n = box_axes(boxes)
    d = points - boxes[..., [Box.X, Box.Y]]
    along = d[..., 0] * u[..., 0] + d[..., 1] * u[..., 1]
    across = d[..., 0] * n[..., 0] + d[..., 1] * n[..., 1]
    return (np.abs(along) <= 0.5 * boxes[..., Box.LENGTH]) & (
        np.abs(across) <= 0.5 * boxes[..., Box.WIDTH]
    )


def segments_hit_boxes(p0: np.ndarray, p1: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Whether the segments ``p0 -> p1`` (``[..., 2]``) cross ``boxes`` (slab method).

    In the box frame the box is ``|x| <= hl, |y| <= hw``; the segment ``p0 + t (p1 - p0)``,
    ``t in [0, 1]``, meets it iff the parameter intervals of both slabs intersect.
    A segment that only touches an edge counts as hitting it.
    """
    u, n = box_axes(boxes)
    c = boxes[..., [Box.X, Box.Y]]
    a = p0 - c
    d = p1 - p0
    ax = a[..., 0] * u[..., 0] + a[..., 1] * u[..., 1]
    ay = a[..., 0] * n[..., 0] + a[..., 1] * n[..., 1]
    dx = d[..., 0] * u[..., 0] + d[..., 1] * u[..., 1]
    dy = d[..., 0] * n[..., 0] + d[..., 1] * n[..., 1]
    t_lo = np.zeros(np.broadcast_shapes(ax.shape, boxes.shape[:-1]))
    t_hi = np.ones_like(t_lo)
    for start, delta, half in (
        (ax, dx, 0.5 * boxes[..., Box.LENGTH]),
        (ay, dy, 0.5 * boxes[..., Box.WIDTH]),
    ):
        parallel = np.abs(delta) < 1e-12
        safe = np.where(parallel, 1.0, delta)
        t1 = (-half - start) / safe
        t2 = (half - start) / safe
        lo = np.where(
            parallel, np.where(np.abs(start) <= half, -np.inf, np.inf), np.minimum(t1, t2)
        )
        hi = np.where(
            parallel, np.where(np.abs(start) <= half, np.inf, -np.inf), np.maximum(t1, t2)
        )
        t_lo = np.maximum(t_lo, lo)
        t_hi = np.minimum(t_hi, hi)
    return t_lo <= t_hi


def grown_boxes(boxes: np.ndarray, front_m: float, back_m: float, side_m: float) -> np.ndarray:
    """``boxes`` grown by ``front_m`` ahead, ``back_m`` behind and ``side_m`` on each side."""
    out = boxes.copy()
    shift = 0.5 * (front_m - back_m)
    out[..., Box.X] += shift * np.cos(boxes[..., Box.YAW])
    out[..., Box.Y] += shift * np.sin(boxes[..., Box.YAW])
    out[..., Box.LENGTH] += front_m + back_m
    out[..., Box.WIDTH] += 2.0 * side_m
    return out


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Angle wrapped to ``[-pi, pi)``."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def boxes_overlap_pruned(
    a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None
) -> np.ndarray:
    """:func:`boxes_overlap` that runs the separating-axis test only on nearby pairs.

    Boxes whose circumscribed circles are apart cannot overlap; in a typical decision almost
    every pair is far apart, so the exact test runs on few (often zero) pairs.
    """
    shape = np.broadcast_shapes(a.shape[:-1], b.shape[:-1])
    dx = b[..., Box.X] - a[..., Box.X]
    dy = b[..., Box.Y] - a[..., Box.Y]
    ra = 0.5 * np.hypot(a[..., Box.LENGTH], a[..., Box.WIDTH])
    rb = 0.5 * np.hypot(b[..., Box.LENGTH], b[..., Box.WIDTH])
    close = np.broadcast_to(dx * dx + dy * dy <= (ra + rb) ** 2, shape)
    if mask is not None:
        close = close & mask
    out = np.zeros(shape, dtype=bool)
    if close.any():
        aa = np.broadcast_to(a, (*shape, a.shape[-1]))[close]
        bb = np.broadcast_to(b, (*shape, b.shape[-1]))[close]
        out[close] = boxes_overlap(aa, bb)
    return out
