"""The belief tree's drawing: where its nodes go, their colours, its edges and marks.

A decision's IS-DESPOT* tree (paper Sec. IV) is laid out by depth (x, to the right) and
branch order (y, downwards; :func:`viewer.geometry.layout_tree`) in a region of the scene
below the road, coloured by bound gap U - L or by value (L + U) / 2; the chosen action
path, pruned nodes (crosses), blocked nodes (squares) and the selected node get their own
line segments. Arrays only: the app turns them into viser handles, in the order it draws.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from viewer import geometry as geo

COLOR_MODES: tuple[str, ...] = ("bound gap U-L", "value (L+U)/2")

TREE_GAP_M = 8.0  # between the road layout and the tree region
TREE_HEIGHT_M = 30.0
TREE_Z_M = 0.3  # above the translucent sensor fan, which may reach the region
_LIFT = np.array([0.0, 0.0, 0.01])  # draws the chosen path over the plain edges

EDGE_RGB = (150, 150, 150)
CHOSEN_RGB = (255, 240, 0)
PRUNED_RGB = (90, 0, 0)
BLOCKED_RGB = (230, 0, 230)
SELECTED_RGB = (0, 255, 255)

TreeBox = tuple[float, float, float, float]
"""The tree region: x0, y0 (its lower left corner), width, height [m]."""

NODE_FACES = np.array([[0, 1, 2], [0, 2, 3]], np.uint32)
"""The two triangles of a node's square marker (:func:`node_quad`)."""


def tree_spacing(lay: geo.TreeLayout, box: TreeBox) -> tuple[float, float, float]:
    """Level spacing, branch spacing and node marker side [m] in the tree region."""
    _, _, width, height = box
    dx = width / max(int(lay.depth.max(initial=0)), 1)
    dy = height / max(float(lay.order.max(initial=0)), 1.0)
    return dx, dy, float(np.clip(0.6 * min(dx, dy), 0.15, 3.0))


def node_positions(lay: geo.TreeLayout, box: TreeBox) -> tuple[np.ndarray, float]:
    """Node centres ``[n, 3]`` m (the root at the region's top left) and the marker side [m]."""
    x0, y0, _, height = box
    n = lay.n
    dx, dy, side = tree_spacing(lay, box)
    pos = np.stack([x0 + lay.depth * dx, y0 + height - lay.order * dy,
                    np.full(n, TREE_Z_M)], axis=1)
    return pos, side


def node_colors(tree: Mapping[str, np.ndarray], n: int, mode: str) -> np.ndarray:
    """Per-node colours ``[n, 3]`` uint8 for viser's batched meshes (linear, not sRGB).

    ``mode`` is one of :data:`COLOR_MODES`: the bound gap U - L, or the value (L + U) / 2.
    """
    lo = np.asarray(tree.get("L", np.full(n, np.nan)), dtype=float).reshape(-1)[:n]
    up = np.asarray(tree.get("U", np.full(n, np.nan)), dtype=float).reshape(-1)[:n]
    if mode == COLOR_MODES[0]:
        colors = geo.colormap(geo.normalise(up - lo))
    else:
        colors = geo.colormap(geo.normalise(0.5 * (lo + up)))
    return srgb_to_linear(colors)


def node_quad(side: float) -> np.ndarray:
    """A node's square marker of side ``side`` [m], as 4 vertices ``[4, 3]`` float32."""
    return np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float32) * side / 2


def edge_segments(lay: geo.TreeLayout, pos: np.ndarray) -> np.ndarray:
    """Parent-to-child segments ``[E, 2, 3]``, just under the node markers."""
    child = np.flatnonzero(lay.parent >= 0)
    edge_z = np.array([0.0, 0.0, -0.01])
    return np.stack([pos[lay.parent[child]] + edge_z, pos[child] + edge_z], axis=1)


def chosen_segments(tree: Mapping[str, np.ndarray], lay: geo.TreeLayout,
                    pos: np.ndarray) -> np.ndarray:
    """The edges of the chosen action path (``on_chosen_path`` at both ends), lifted."""
    n = lay.n
    child = np.flatnonzero(lay.parent >= 0)
    chosen = np.asarray(tree.get("on_chosen_path", np.zeros(n)), dtype=bool).reshape(-1)[:n]
    on = child[chosen[child] & chosen[lay.parent[child]]]
    return np.stack([pos[lay.parent[on]], pos[on]], axis=1) + _LIFT


def pruned_segments(tree: Mapping[str, np.ndarray], n: int, pos: np.ndarray,
                    side: float) -> np.ndarray:
    """A cross ``[2, 2, 3]`` on each pruned node, as ``[2 P, 2, 3]`` segments."""
    r = side * 0.8
    pruned = np.flatnonzero(np.asarray(tree.get("pruned", np.zeros(n)),
                                       dtype=bool).reshape(-1)[:n])
    cross = np.array([[[-r, -r, 0.02], [r, r, 0.02]], [[-r, r, 0.02], [r, -r, 0.02]]])
    return (pos[pruned][:, None, None] + cross[None]).reshape(-1, 2, 3)


def blocked_segments(tree: Mapping[str, np.ndarray], n: int, pos: np.ndarray,
                     side: float) -> np.ndarray:
    """A square outline around each blocked node, as ``[4 B, 2, 3]`` segments."""
    r = side * 0.8
    blocked = np.flatnonzero(np.asarray(tree.get("blocked", np.zeros(n)),
                                        dtype=bool).reshape(-1)[:n])
    return (pos[blocked][:, None, None] + square(r)[None]).reshape(-1, 2, 3)


def node_at_ray(positions: np.ndarray, origin: np.ndarray, direction: np.ndarray) -> int | None:
    """Node nearest to where a click ray meets the tree's plane (None if it misses)."""
    if len(positions) == 0 or abs(float(direction[2])) < 1e-9:
        return None
    t = (TREE_Z_M - float(origin[2])) / float(direction[2])
    hit = origin[:2] + t * direction[:2]
    return int(np.argmin(np.linalg.norm(positions[:, :2] - hit, axis=1)))


def srgb_to_linear(rgb: np.ndarray) -> np.ndarray:
    """uint8 sRGB -> uint8 linear: viser's client takes per-instance colours as linear,
    unlike a mesh's single colour, so without this the tree's colour scale washes out."""
    c = rgb.astype(float) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return (lin * 255.0).round().astype(np.uint8)


def square(r: float) -> np.ndarray:
    """Outline of a square of half side ``r`` as ``[4, 2, 3]`` segments (a node marker)."""
    c = np.array([[-r, -r], [r, -r], [r, r], [-r, r]])
    c3 = np.concatenate([c, np.full((4, 1), 0.03)], axis=1)
    return np.stack([c3, np.roll(c3, -1, axis=0)], axis=1)


__all__ = [
    "BLOCKED_RGB",
    "CHOSEN_RGB",
    "COLOR_MODES",
    "EDGE_RGB",
    "NODE_FACES",
    "PRUNED_RGB",
    "SELECTED_RGB",
    "TREE_GAP_M",
    "TREE_HEIGHT_M",
    "TREE_Z_M",
    "TreeBox",
    "blocked_segments",
    "chosen_segments",
    "edge_segments",
    "node_at_ray",
    "node_colors",
    "node_positions",
    "node_quad",
    "pruned_segments",
    "square",
    "srgb_to_linear",
    "tree_spacing",
]
