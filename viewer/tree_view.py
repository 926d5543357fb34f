"""The belief tree's drawing: which nodes are drawn, where, their colours, edges and marks.

A decision's IS-DESPOT* tree (paper Sec. IV) has up to thousands of belief nodes, the root
alone often a hundred children (one per action and observation). Drawn whole it is a grey
smear, so only part of it is drawn (:func:`plan_drawing`, the collapse rule): below a depth
limit a node's children are hidden, above it only its heaviest children (by ``weight``, the
scenarios' importance weight) are drawn; the chosen action path is always drawn, and a node
the user expands shows all its children. A node with hidden children gets a chevron.

The drawn part is laid out by depth (x, to the right) and branch order (y, downwards;
:func:`viewer.geometry.layout_tree`) in a region of the scene below the road, coloured by
bound gap U - L, by value (L + U) / 2 or by the learner's confidence phi (HyPlan, Sec. V);
the chosen action path, pruned nodes (crosses), blocked nodes (squares), nodes closed by
confidence (diamonds: the blend L = (1 - phi) L_tr + phi U closed their gap) and the
selected node get their own line segments. Arrays only: the app turns them into viser
handles, in the order it draws.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from dataclasses import dataclass

import numpy as np

from viewer import geometry as geo

COLOR_MODES: tuple[str, ...] = ("bound gap U-L", "value (L+U)/2", "confidence phi")

TREE_GAP_M = 8.0  # between the road layout and the tree region
TREE_HEIGHT_M = 30.0
TREE_Z_M = 0.3  # above the translucent sensor fan, which may reach the region
_LIFT = np.array([0.0, 0.0, 0.01])  # draws the chosen path over the plain edges

DEFAULT_OPEN_DEPTH = 3
"""Nodes at this depth or deeper show no children until expanded (the chosen path aside)."""
DEFAULT_MAX_CHILDREN = 4
"""Above the open depth, a node shows its heaviest children only, this many."""

EDGE_RGB = (150, 150, 150)
CHOSEN_RGB = (255, 240, 0)
PRUNED_RGB = (90, 0, 0)
BLOCKED_RGB = (230, 0, 230)
CONFIDENCE_RGB = (0, 170, 80)
COLLAPSED_RGB = (40, 40, 40)
SELECTED_RGB = (0, 255, 255)

TreeBox = tuple[float, float, float, float]
"""The tree region: x0, y0 (its lower left corner), width, height [m]."""

NODE_FACES = np.array([[0, 1, 2], [0, 2, 3]], np.uint32)
"""The two triangles of a node's square marker (:func:`node_quad`)."""


def flag(tree: Mapping[str, np.ndarray], name: str, n: int) -> np.ndarray:
    """Boolean array ``name`` of the tree as ``[n]`` (all False where it is absent)."""
    out = np.zeros(n, dtype=bool)
    if name in tree:
        arr = np.asarray(tree[name]).reshape(-1)[:n]
        out[:len(arr)] = np.nan_to_num(arr.astype(float)) != 0
    return out


def values(tree: Mapping[str, np.ndarray], name: str, n: int) -> np.ndarray:
    """Float array ``name`` of the tree as ``[n]`` (NaN where it is absent)."""
    out = np.full(n, np.nan)
    if name in tree:
        arr = np.asarray(tree[name], dtype=float).reshape(-1)[:n]
        out[:len(arr)] = arr
    return out


# --- the collapse rule ---

@dataclass(frozen=True)
class TreeDrawing:
    """The drawn part of a tree of ``n`` nodes.

    ``nodes [m]`` the drawn node ids (ascending), ``layout`` their layout (rows follow
    ``nodes``), ``n_children [m]`` and ``n_hidden [m]`` each drawn node's children in the
    tree and those of them not drawn.
    """

    n: int
    nodes: np.ndarray
    layout: geo.TreeLayout
    n_children: np.ndarray
    n_hidden: np.ndarray

    @property
    def m(self) -> int:
        return int(self.nodes.shape[0])

    def row(self, node: int) -> int | None:
        """The drawn row of tree node ``node`` (None when it is not drawn)."""
        i = int(np.searchsorted(self.nodes, node))
        return i if i < self.m and int(self.nodes[i]) == node else None


def _structure(parent: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sanitised parents (-1: root or damaged), reachability from a root, and levels."""
    par = np.asarray(parent).astype(np.int64).reshape(-1)
    n = len(par)
    idx = np.arange(n)
    valid = (par >= 0) & (par < n) & (par != idx)
    par = np.where(valid, par, -1)
    safe = np.where(valid, par, 0)
    reach = ~valid
    level = np.zeros(n, dtype=np.int64)
    # Grow from the roots one level per pass: as many passes as the tree is deep; nodes on
    # a parent cycle are never reached.
    for d in range(1, n + 1):
        new = ~reach & valid & reach[safe]
        if not new.any():
            break
        level[new] = d
        reach = reach | new
    return par, reach, level


def plan_drawing(tree: Mapping[str, np.ndarray], open_depth: int = DEFAULT_OPEN_DEPTH,
                 max_children: int = DEFAULT_MAX_CHILDREN,
                 expanded: Collection[int] = (), collapsed: Collection[int] = ()) -> TreeDrawing:
    """Which nodes of ``tree`` are drawn, and their layout (the collapse rule).

    A root is drawn; a child is drawn when its parent is drawn and

    - it is on the chosen path (``on_chosen_path``), or
    - its parent is in ``expanded`` (all children shown), or
    - its parent is above ``open_depth`` (depth < open_depth), not in ``collapsed``, and
      the child is among its parent's ``max_children`` heaviest children (``weight``,
      ties by index; every child when the tree has no weights).

    Drawn siblings keep the search's order (index order) in the layout.
    """
    par, reach, level = _structure(tree["parent"])
    n = len(par)
    has_parent = par >= 0
    safe = np.where(has_parent, par, 0)
    weight = np.nan_to_num(values(tree, "weight", n), nan=-np.inf)
    # Rank among siblings: sort by parent, then weight (heaviest first), then index.
    by = np.lexsort((np.arange(n), -weight, np.where(has_parent, par, n)))
    sorted_par = np.where(has_parent, par, n)[by]
    first = np.searchsorted(sorted_par, sorted_par, side="left")
    rank = np.empty(n, dtype=np.int64)
    rank[by] = np.arange(n) - first
    exp = np.zeros(n, dtype=bool)
    col = np.zeros(n, dtype=bool)
    exp[[i for i in expanded if 0 <= i < n]] = True
    col[[i for i in collapsed if 0 <= i < n]] = True
    default_open = (level[safe] < open_depth) & ~col[safe] & (rank < max_children)
    allowed = has_parent & (flag(tree, "on_chosen_path", n) | exp[safe] | default_open)
    drawn = ~has_parent
    for _ in range(int(level.max(initial=0))):
        new = drawn | (allowed & drawn[safe])
        if (new == drawn).all():
            break
        drawn = new
    drawn &= reach
    nodes = np.flatnonzero(drawn)
    row_of = np.full(n, -1, dtype=np.int64)
    row_of[nodes] = np.arange(len(nodes))
    sub_parent = np.where(has_parent[nodes], row_of[safe[nodes]], -1)
    lay = geo.layout_tree(sub_parent, level[nodes])
    n_children = np.bincount(par[has_parent], minlength=n)
    n_drawn = np.bincount(par[has_parent & drawn], minlength=n)
    return TreeDrawing(n=n, nodes=nodes, layout=lay, n_children=n_children[nodes],
                       n_hidden=(n_children - n_drawn)[nodes])


def ancestors(parent: np.ndarray, node: int) -> list[int]:
    """The ancestors of ``node``, its parent first (stops at a root or a cycle)."""
    par = np.asarray(parent).astype(np.int64).reshape(-1)
    out: list[int] = []
    seen = {node}
    p = int(par[node]) if 0 <= node < len(par) else -1
    while 0 <= p < len(par) and p not in seen:
        out.append(p)
        seen.add(p)
        p = int(par[p])
    return out


# --- geometry of the drawn part ---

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

    ``mode`` is one of :data:`COLOR_MODES`: the bound gap U - L or the value (L + U) / 2,
    both scaled to the tree's range, or the confidence phi on its own [0, 1] scale (grey
    where the critic did not evaluate the node, and for trees without phi).
    """
    lo, up = values(tree, "L", n), values(tree, "U", n)
    if mode == COLOR_MODES[0]:
        colors = geo.colormap(geo.normalise(up - lo))
    elif mode == COLOR_MODES[2]:
        colors = geo.colormap(np.clip(values(tree, "phi", n), 0.0, 1.0))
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


def chosen_segments(tree: Mapping[str, np.ndarray], drawing: TreeDrawing,
                    pos: np.ndarray) -> np.ndarray:
    """The drawn edges of the chosen action path (``on_chosen_path`` at both ends), lifted."""
    lay = drawing.layout
    child = np.flatnonzero(lay.parent >= 0)
    chosen = flag(tree, "on_chosen_path", drawing.n)[drawing.nodes]
    on = child[chosen[child] & chosen[lay.parent[child]]]
    return np.stack([pos[lay.parent[on]], pos[on]], axis=1) + _LIFT


def _marks(rows: np.ndarray, pos: np.ndarray, shape: np.ndarray) -> np.ndarray:
    """``shape [k, 2, 3]`` segments around each drawn row's centre, as ``[k R, 2, 3]``."""
    return (pos[rows][:, None, None] + shape[None]).reshape(-1, 2, 3)


def pruned_segments(tree: Mapping[str, np.ndarray], drawing: TreeDrawing, pos: np.ndarray,
                    side: float) -> np.ndarray:
    """A cross on each drawn pruned node, as ``[2 P, 2, 3]`` segments."""
    r = side * 0.8
    rows = np.flatnonzero(flag(tree, "pruned", drawing.n)[drawing.nodes])
    cross = np.array([[[-r, -r, 0.02], [r, r, 0.02]], [[-r, r, 0.02], [r, -r, 0.02]]])
    return _marks(rows, pos, cross)


def blocked_segments(tree: Mapping[str, np.ndarray], drawing: TreeDrawing, pos: np.ndarray,
                     side: float) -> np.ndarray:
    """A square outline around each drawn blocked node, as ``[4 B, 2, 3]`` segments."""
    rows = np.flatnonzero(flag(tree, "blocked", drawing.n)[drawing.nodes])
    return _marks(rows, pos, square(side * 0.8))


def confidence_segments(tree: Mapping[str, np.ndarray], drawing: TreeDrawing,
                        pos: np.ndarray, side: float) -> np.ndarray:
    """A diamond around each drawn node closed by confidence, as ``[4 C, 2, 3]`` segments."""
    rows = np.flatnonzero(flag(tree, "closed_by_confidence", drawing.n)[drawing.nodes])
    r = side * 1.1
    c = np.array([[0.0, r, 0.04], [r, 0.0, 0.04], [0.0, -r, 0.04], [-r, 0.0, 0.04]])
    return _marks(rows, pos, np.stack([c, np.roll(c, -1, axis=0)], axis=1))


def collapsed_segments(drawing: TreeDrawing, pos: np.ndarray, side: float) -> np.ndarray:
    """A chevron right of each drawn node that has hidden children, ``[2 H, 2, 3]``."""
    rows = np.flatnonzero(drawing.n_hidden > 0)
    r = side * 0.5
    x0, x1 = side * 0.75, side * 0.75 + r
    chevron = np.array([[[x0, r, 0.02], [x1, 0.0, 0.02]], [[x1, 0.0, 0.02], [x0, -r, 0.02]]])
    return _marks(rows, pos, chevron)


def node_at_ray(positions: np.ndarray, origin: np.ndarray, direction: np.ndarray) -> int | None:
    """Row nearest to where a click ray meets the tree's plane (None if it misses).

    Rows with non-finite positions (nodes not drawn) are never hit.
    """
    if len(positions) == 0 or abs(float(direction[2])) < 1e-9:
        return None
    t = (TREE_Z_M - float(origin[2])) / float(direction[2])
    hit = origin[:2] + t * direction[:2]
    dist = np.linalg.norm(positions[:, :2] - hit, axis=1)
    dist = np.where(np.isfinite(dist), dist, np.inf)
    if not np.isfinite(dist).any():
        return None
    return int(np.argmin(dist))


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
    "COLLAPSED_RGB",
    "COLOR_MODES",
    "CONFIDENCE_RGB",
    "DEFAULT_MAX_CHILDREN",
    "DEFAULT_OPEN_DEPTH",
    "EDGE_RGB",
    "NODE_FACES",
    "PRUNED_RGB",
    "SELECTED_RGB",
    "TREE_GAP_M",
    "TREE_HEIGHT_M",
    "TREE_Z_M",
    "TreeBox",
    "TreeDrawing",
    "ancestors",
    "blocked_segments",
    "chosen_segments",
    "collapsed_segments",
    "confidence_segments",
    "edge_segments",
    "flag",
    "node_at_ray",
    "node_colors",
    "node_positions",
    "node_quad",
    "plan_drawing",
    "pruned_segments",
    "square",
    "srgb_to_linear",
    "tree_spacing",
    "values",
]
