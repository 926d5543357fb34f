"""Pure-numpy geometry for the replay viewer: layout meshes, the sensor fan, tree layout.

Nothing here talks to viser, so each builder is unit-testable on its own and the app only
hands the arrays over. Coordinates are the recording's map frame (x, y [m], yaw [rad],
z up); meshes are ``vertices [V, 3] float32`` and ``faces [F, 3] uint32``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

KIND_NAMES_DEFAULT: tuple[str, ...] = ("ROAD", "SIDEWALK", "OBSTACLE")
"""Integer layout kinds when a file gives no ``kind_names`` (envs.SurfaceKind's order)."""

# Drawing style by kind name: RGB 0-255, top height [m], and whether it is a solid box
# (obstacles) or a flat slab (surfaces). Unknown kinds get the fallback.
KIND_STYLE: dict[str, tuple[tuple[int, int, int], float, bool]] = {
    "ROAD": ((89, 89, 97), 0.02, False),
    "SIDEWALK": ((179, 179, 166), 0.12, False),
    "CURB": ((204, 204, 191), 0.15, False),
    "OBSTACLE": ((51, 89, 204), 1.5, True),
    "PARKED_CAR": ((51, 89, 204), 1.5, True),
    "BUILDING": ((140, 115, 102), 4.0, True),
}
FALLBACK_STYLE: tuple[tuple[int, int, int], float, bool] = ((153, 77, 153), 0.5, True)


def yaw_to_wxyz(yaw: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of a rotation by ``yaw`` [rad] about +z."""
    return (float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2)))


def rect_corners(rects: np.ndarray) -> np.ndarray:
    """Corners of oriented rectangles, counter-clockwise.

    Args:
        rects: ``[M, 5]`` (cx, cy [m], yaw [rad], length, width [m]).

    Returns:
        ``[M, 4, 2]`` m.
    """
    rects = np.asarray(rects, dtype=float).reshape(-1, 5)
    half = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=float) * 0.5
    local = half[None] * rects[:, None, 3:5]  # [M, 4, 2]
    c, s = np.cos(rects[:, 2])[:, None], np.sin(rects[:, 2])[:, None]
    x = rects[:, None, 0] + c * local[..., 0] - s * local[..., 1]
    y = rects[:, None, 1] + s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y], axis=-1)


def slab_mesh(rects: np.ndarray, z: float) -> tuple[np.ndarray, np.ndarray]:
    """Flat quads at height ``z`` for ``rects [M, 5]``, merged into one mesh (2 faces each)."""
    corners = rect_corners(rects)
    m = len(corners)
    verts = np.concatenate([corners.reshape(-1, 2), np.full((4 * m, 1), z)], axis=1)
    base = (np.arange(m) * 4)[:, None, None]
    faces = (base + np.array([[[0, 1, 2], [0, 2, 3]]])).reshape(-1, 3)
    return verts.astype(np.float32), faces.astype(np.uint32)


def box_mesh(rects: np.ndarray, height: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed boxes from z = 0 to ``height`` over ``rects [M, 5]``, one merged mesh."""
    corners = rect_corners(rects)
    m = len(corners)
    bottom = np.concatenate([corners, np.zeros((m, 4, 1))], axis=2)
    top = np.concatenate([corners, np.full((m, 4, 1), height)], axis=2)
    verts = np.concatenate([bottom, top], axis=1).reshape(-1, 3)  # 8 per box: 0-3 low, 4-7 high
    # Outward-facing triangles for a counter-clockwise footprint.
    one = np.array([
        [4, 5, 6], [4, 6, 7],  # top
        [0, 2, 1], [0, 3, 2],  # bottom
        [0, 1, 5], [0, 5, 4], [1, 2, 6], [1, 6, 5],
        [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7],
    ])
    faces = ((np.arange(m) * 8)[:, None, None] + one[None]).reshape(-1, 3)
    return verts.astype(np.float32), faces.astype(np.uint32)


def sector_mesh(radius_m: float, half_angle_rad: float, z: float,
                n_segments: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """A fan (circular sector) in the ego frame: apex at the origin, centred on +x."""
    angles = np.linspace(-half_angle_rad, half_angle_rad, n_segments + 1)
    rim = np.stack([radius_m * np.cos(angles), radius_m * np.sin(angles),
                    np.full_like(angles, z)], axis=1)
    verts = np.concatenate([[[0.0, 0.0, z]], rim]).astype(np.float32)
    i = np.arange(1, n_segments + 1)
    faces = np.stack([np.zeros_like(i), i, i + 1], axis=1).astype(np.uint32)
    return verts, faces


def polyline_segments(points: np.ndarray, z: float) -> np.ndarray:
    """``[P, 2]`` polyline (NaN rows dropped) -> ``[P-1, 2, 3]`` line segments at height z."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) < 2:
        return np.zeros((0, 2, 3), dtype=np.float32)
    p3 = np.concatenate([pts, np.full((len(pts), 1), z)], axis=1)
    return np.stack([p3[:-1], p3[1:]], axis=1).astype(np.float32)


def kind_name(kind: object, kind_names: list[str] | tuple[str, ...]) -> str:
    """Name of a layout kind that is an int (index into ``kind_names``) or a string."""
    if isinstance(kind, str) and not kind.lstrip("-").isdigit():
        return kind.upper()
    try:
        idx = int(kind)  # type: ignore[call-overload]
    except (TypeError, ValueError):
        return str(kind).upper()
    return kind_names[idx].upper() if 0 <= idx < len(kind_names) else f"KIND{idx}"


# --- belief tree ---

@dataclass(frozen=True)
class TreeLayout:
    """Where each node of a planner tree is drawn.

    ``depth [n]`` levels (root 0), ``order [n]`` branch order (leaves 0, 1, 2, ... in
    depth-first order, inner nodes at the middle of their children), ``parent [n]``
    (-1 for roots, also for out-of-range parents in a damaged record).
    """

    depth: np.ndarray
    order: np.ndarray
    parent: np.ndarray

    @property
    def n(self) -> int:
        return int(self.depth.shape[0])


def layout_tree(parent: np.ndarray, depth: np.ndarray | None = None) -> TreeLayout:
    """Tidy layout of a tree stored as a parent array (node = row).

    Children are visited in index order, which is the planner's expansion order
    (action, then observation), so sibling order on screen matches the search.
    """
    par = np.asarray(parent).astype(np.int64).reshape(-1)
    n = len(par)
    idx = np.arange(n)
    valid = (par >= 0) & (par < n) & (par != idx)
    par = np.where(valid, par, -1)
    # Children lists as one sort (no per-node Python lists to grow).
    child_order = np.argsort(np.where(valid, par, n), kind="stable")
    n_children = np.bincount(par[valid], minlength=n)
    start = np.concatenate([[0], np.cumsum(n_children)])
    order = np.zeros(n, dtype=float)
    levels = np.zeros(n, dtype=np.int64)
    seen = np.zeros(n, dtype=bool)
    leaf = 0
    for root in np.flatnonzero(~valid):
        # Iterative post-order DFS: (node, expanded?) pairs.
        stack: list[tuple[int, bool]] = [(int(root), False)]
        while stack:
            node, expanded = stack.pop()
            kids = child_order[start[node]:start[node + 1]]
            if expanded:
                order[node] = 0.5 * (order[kids[0]] + order[kids[-1]])
                continue
            if seen[node]:
                continue
            seen[node] = True
            kids = kids[~seen[kids]]
            if len(kids) == 0:
                order[node] = leaf
                leaf += 1
                continue
            levels[kids] = levels[node] + 1
            stack.append((node, True))
            stack.extend((int(k), False) for k in kids[::-1])
    # Nodes on a parent cycle are never reached from a root; park them at the end.
    lost = np.flatnonzero(~seen)
    order[lost] = leaf + np.arange(len(lost))
    if depth is not None and len(np.asarray(depth).reshape(-1)) == n:
        levels = np.asarray(depth).reshape(-1).astype(np.int64)
    return TreeLayout(depth=levels, order=order, parent=par)


def colormap(values: np.ndarray) -> np.ndarray:
    """``[n]`` values in [0, 1] (NaN allowed) -> ``[n, 3]`` uint8, blue - yellow - red.

    NaN maps to grey: a node without bounds is not mistaken for a tight one.
    """
    v = np.clip(np.nan_to_num(np.asarray(values, dtype=float), nan=-1.0), -1.0, 1.0)
    stops = np.array([[40, 90, 230], [240, 220, 40], [220, 40, 40]], dtype=float)
    t = np.clip(v, 0.0, 1.0) * 2
    lo = np.minimum(t.astype(int), 1)
    frac = (t - lo)[:, None]
    rgb = stops[lo] * (1 - frac) + stops[lo + 1] * frac
    rgb[v < 0] = (128, 128, 128)
    return rgb.round().astype(np.uint8)


def normalise(values: np.ndarray) -> np.ndarray:
    """Min-max scaling to [0, 1] over the finite entries; a constant array maps to 0."""
    v = np.asarray(values, dtype=float)
    finite = np.isfinite(v)
    if not finite.any():
        return np.full_like(v, np.nan)
    lo, hi = v[finite].min(), v[finite].max()
    if hi - lo < 1e-12:
        return np.where(finite, 0.0, np.nan)
    return (v - lo) / (hi - lo)
