"""The 84x84x3 intention image (paper Section III-A, Fig. 1).

The intention image is ego-centric: the ego sits near the bottom, heading up, and each
channel carries one kind of information so a CNN can tell them apart:

- channel 0, static costmap: road 0, sidewalk 120, obstacles and outside the map 255;
- channel 1, exo agents: their boxes 255 and their predicted paths fading along time;
- channel 2, the ego: its footprint 255, its planned path 200, its past path 100.

The static layer of a layout is rasterised once in world coordinates and cached; each image
warps it with one ``cv2.warpAffine`` and draws the dynamic parts on top.
:meth:`IntentionRenderer.render_batch` draws the images of many search nodes in one call
with compiled twins of those cv2 calls (:mod:`envs._render_kernels`), pixel for pixel.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np

from envs import _render_kernels as rk
from envs.backend import resolve_backend
from envs.config import EgoConfig
from envs.geometry import box_corners
from envs.scenarios import FAMILIES, SurfaceKind, layout

STATIC_VALUES = {SurfaceKind.ROAD: 0, SurfaceKind.SIDEWALK: 120, SurfaceKind.OBSTACLE: 255}
OUTSIDE_VALUE = 255
EGO_PAST_VALUE, EGO_PLAN_VALUE, EGO_BOX_VALUE = 100, 200, 255
EXO_BOX_VALUE = 255
_DEFAULT_EGO_SIZE_M = (EgoConfig().length_m, EgoConfig().width_m)
"""(length, width) m of the ego drawn when a caller gives no ``ego_size``: the simulator's."""


@dataclass(frozen=True)
class ImageConfig:
    size_px: int = 84
    metres_per_px: float = 0.5
    ego_row_px: int = 63  # the ego's row: 31.5 m visible ahead, 10.5 m behind
    static_metres_per_px: float = 0.25  # resolution of the cached world raster
    path_thickness_px: int = 1


class _StaticRaster:
    """A layout's surface classes rasterised in world coordinates."""

    def __init__(self, family: str, res: float) -> None:
        lay = layout(family)
        corners = box_corners(lay.rects)  # [K, 4, 2]
        lo = corners.reshape(-1, 2).min(axis=0) - 5.0
        hi = corners.reshape(-1, 2).max(axis=0) + 5.0
        self.origin = lo
        self.res = res
        # Raster pixel -> world, homogeneous: the renderer composes it with world -> image.
        self.raster_to_world = np.array(
            [[res, 0.0, lo[0]], [0.0, res, lo[1]], [0, 0, 1.0]]
        )
        w, h = np.ceil((hi - lo) / res).astype(int)
        img = np.full((h, w), OUTSIDE_VALUE, np.uint8)
        # Draw roads, then sidewalks, then obstacles so that solid things win.
        for kind in (SurfaceKind.ROAD, SurfaceKind.SIDEWALK, SurfaceKind.OBSTACLE):
            for c in corners[lay.kinds == kind]:
                cv2.fillPoly(img, [self.to_px(c).astype(np.int32)], int(STATIC_VALUES[kind]))
        self.image = img
        # With a ring of the border value, for render_batch's warp kernel.
        self.padded = cv2.copyMakeBorder(img, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=OUTSIDE_VALUE)

    def to_px(self, xy: np.ndarray) -> np.ndarray:
        """World points to raster pixel coordinates (column = x, row = y)."""
        return (xy - self.origin) / self.res


class IntentionRenderer:
    """Draws intention images; one instance caches the static rasters of all layouts."""

    def __init__(self, config: ImageConfig | None = None) -> None:
        self.config = config or ImageConfig()
        self._static: dict[str, _StaticRaster] = {}

    def static(self, family: str) -> _StaticRaster:
        if family not in self._static:
            if family not in FAMILIES:
                raise KeyError(f"unknown layout {family!r}; allowed: {', '.join(FAMILIES)}")
            self._static[family] = _StaticRaster(family, self.config.static_metres_per_px)
        return self._static[family]

    def world_to_image(self, x: float, y: float, yaw: float) -> np.ndarray:
        """2x3 affine map from world metres to image pixels for an ego at (x, y, yaw).

        Image column grows to the ego's right, row grows backwards, so "ahead" is up.
        """
        c = self.config
        k = 1.0 / c.metres_per_px
        cy, sy = np.cos(yaw), np.sin(yaw)
        # forward f = (p - e) . (c, s); left l = (p - e) . (-s, c);
        # col = centre - l k, row = ego_row - f k.
        a = np.array([[sy * k, -cy * k, 0.0], [-cy * k, -sy * k, 0.0]])
        a[:, 2] = np.array([c.size_px / 2.0, float(c.ego_row_px)]) - a[:, :2] @ np.array([x, y])
        return a

    def render(
        self,
        family: str,
        ego_pose: np.ndarray,
        ego_size: tuple[float, float] = _DEFAULT_EGO_SIZE_M,
        exo_boxes: np.ndarray | None = None,
        exo_paths: np.ndarray | None = None,
        ego_past: np.ndarray | None = None,
        ego_plan: np.ndarray | None = None,
    ) -> np.ndarray:
        """One intention image.

        Args:
            family: the scene's layout (scenario family name).
            ego_pose: ``[3]`` (x m, y m, yaw rad).
            exo_boxes: ``[N, len(Box)]`` of the agents to draw (the visible ones).
            exo_paths: ``[N, T, 2]`` m predicted paths.
            ego_past: ``[H, 2]`` m, oldest first. ego_plan: ``[P, 2]`` m.
        Returns:
            ``uint8 [84, 84, 3]``.
        """
        c = self.config
        st = self.static(family)
        a = self.world_to_image(*ego_pose)
        m = a @ st.raster_to_world  # raster pixel -> world -> image
        size = (c.size_px, c.size_px)
        static = cv2.warpAffine(
            st.image, m, size, flags=cv2.INTER_NEAREST, borderValue=OUTSIDE_VALUE
        )
        exo = np.zeros(size, np.uint8)
        if exo_paths is not None and exo_paths.size:
            t = exo_paths.shape[1]
            # Python int pairs: cv2 parses them faster than numpy scalars (same pixels).
            pix = self._to_px(a, exo_paths.reshape(-1, 2)).reshape(exo_paths.shape).tolist()
            for seg in range(t - 1, 0, -1):  # far future first, so near future is on top
                val = _segment_value(seg, t)
                for p in pix:
                    cv2.line(exo, tuple(p[seg - 1]), tuple(p[seg]), val, c.path_thickness_px)
        if exo_boxes is not None and len(exo_boxes):
            polys = self._to_px(a, _box_corners(exo_boxes).reshape(-1, 2)).reshape(-1, 4, 2)
            cv2.fillPoly(exo, list(polys), EXO_BOX_VALUE)
        ego = np.zeros(size, np.uint8)
        if ego_past is not None and len(ego_past) > 1:
            cv2.polylines(
                ego, [self._to_px(a, ego_past)], False, EGO_PAST_VALUE, c.path_thickness_px
            )
        if ego_plan is not None and len(ego_plan) > 1:
            cv2.polylines(
                ego, [self._to_px(a, ego_plan)], False, EGO_PLAN_VALUE, c.path_thickness_px
            )
        box = np.array([[ego_pose[0], ego_pose[1], ego_pose[2], ego_size[0], ego_size[1]]])
        cv2.fillPoly(ego, [self._to_px(a, _box_corners(box)[0])], EGO_BOX_VALUE)
        return np.stack([static, exo, ego], axis=-1)

    @staticmethod
    def _to_px(a: np.ndarray, xy: np.ndarray) -> np.ndarray:
        return np.rint(xy @ a[:, :2].T + a[:, 2]).astype(np.int32)

    def render_batch(
        self,
        family: str,
        ego_poses: np.ndarray,
        ego_size: tuple[float, float] = _DEFAULT_EGO_SIZE_M,
        exo_boxes: np.ndarray | None = None,
        exo_mask: np.ndarray | None = None,
        exo_paths: np.ndarray | None = None,
        ego_past: np.ndarray | None = None,
        ego_now: np.ndarray | None = None,
        ego_plan: np.ndarray | None = None,
        backend: str | None = None,
    ) -> np.ndarray:
        """The intention images of m nodes of one scene: ``render`` of each, in one call.

        Image j is ``render(family, ego_poses[j], ego_size, exo_boxes[j][exo_mask[j]],
        exo_paths[j][exo_mask[j]], concatenate([ego_past, ego_now[j:j+1]]), ego_plan)``,
        pixel for pixel (``tests/envs/test_render_batch.py``): the drawing kernels redo
        cv2's integer line and polygon algorithms, the point transforms repeat render's
        float operations, and the static layer is warped by the kernel except for the rare
        image with a source coordinate at a rounding tie, which cv2 warps itself (see
        :mod:`envs._render_kernels`). The equality rests on this build's cv2 (IPP's warp)
        and numpy's BLAS (FMA kernels, checked once by a probe, else numpy's own matmul);
        the tests check both.

        The critic's new nodes, for example (rows ``[m, C]``, exo ``[m, N, len(Exo)]``)::

            renderer.render_batch(
                family, ego[:, [Ego.X, Ego.Y, Ego.YAW]], (length, width),
                exo_boxes=boxes, exo_mask=exo[..., Exo.PRESENT] > 0.5, exo_paths=paths,
                ego_past=ctx.ego_past, ego_now=ego[:, [Ego.X, Ego.Y]], ego_plan=ctx.plan,
            )

        Args:
            family: the scene's layout (scenario family name).
            ego_poses: ``[m, 3]`` (x m, y m, yaw rad) of each node's ego.
            ego_size: (length m, width m) of the ego.
            exo_boxes: ``[m, N, len(Box)]`` exo agents padded to N; None: none.
            exo_mask: ``[m, N]`` bool, which of the N are drawn; None: all.
            exo_paths: ``[m, N, T, 2]`` m predicted paths (the same mask); None: none.
            ego_past: ``[H, 2]`` m, oldest first, shared by all nodes.
            ego_now: ``[m, 2]`` m appended to ``ego_past`` per node (the node's ego
                position); None: the shared past alone.
            ego_plan: ``[P, 2]`` m, shared.
            backend: ``"numba"`` (kernels) or ``"numpy"`` (``render`` per node, the
                reference); None: :func:`envs.backend.get_backend`.
        Returns:
            ``uint8 [m, 84, 84, 3]``.
        """
        args = _batch_args(
            ego_poses, ego_size, exo_boxes, exo_mask, exo_paths, ego_past, ego_now, ego_plan
        )
        m, s = args.poses.shape[0], self.config.size_px
        if resolve_backend(backend) == "numba":
            return self._render_batch_kernel(family, args)
        out = np.empty((m, s, s, 3), np.uint8)
        for j in range(m):
            out[j] = self.render(
                family, args.poses[j], args.size,
                exo_boxes=None if exo_boxes is None else args.boxes[j][args.box_mask[j]],
                exo_paths=None if exo_paths is None else args.paths[j][args.path_mask[j]],
                ego_past=args.past[j], ego_plan=args.plan[0],
            )  # fmt: skip
        return out

    def _render_batch_kernel(
        self, family: str, args: _BatchArgs, fused: bool | None = None
    ) -> np.ndarray:
        """The kernels' images; ``fused`` None asks the probe (:func:`_blas_is_fma`)."""
        c = self.config
        st = self.static(family)
        poses, size, boxes, box_mask, mask, paths, past, plan = args
        m, t = paths.shape[0], paths.shape[2]
        out = np.empty((m, c.size_px, c.size_px, 3), np.uint8)
        if m == 0:
            return out
        fused = _blas_is_fma() if fused is None else fused
        a = self.world_to_image_batch(poses, fused)
        if fused:
            pix = rk.node_pixels(
                a, paths, mask, boxes, box_mask, np.cos(boxes[..., 2]), np.sin(boxes[..., 2]),
                poses, size, np.cos(poses[:, 2]), np.sin(poses[:, 2]), past, plan[0],
            )  # fmt: skip
        else:
            pix = _node_pixels_numpy(a, args)
        exo_px, box_px, ego_px, past_px, plan_px = pix
        values = np.array([EXO_BOX_VALUE, EGO_PAST_VALUE, EGO_PLAN_VALUE, EGO_BOX_VALUE])
        ok = rk.render_nodes(
            out, st.padded, a, st.raster_to_world, rk.TIE_EPS, exo_px, mask,
            _segment_values(t), box_px, box_mask, past_px, plan_px, ego_px, values,
        )  # fmt: skip
        for j in np.flatnonzero(~ok):  # a rounding tie: cv2's own warp decides
            out[j, :, :, 0] = cv2.warpAffine(
                st.image, a[j] @ st.raster_to_world, (c.size_px, c.size_px),
                flags=cv2.INTER_NEAREST, borderValue=OUTSIDE_VALUE,
            )  # fmt: skip
        return out

    def world_to_image_batch(self, poses: np.ndarray, fused: bool | None = None) -> np.ndarray:
        """``[m, 2, 3]``: :meth:`world_to_image` of each pose ``[m, 3]``, bit for bit.

        ``fused``: use the compiled twin of numpy's gemv (True), numpy's batched matmul
        (False, one BLAS call per pose, as ``world_to_image``) or ask the probe (None).
        """
        c = self.config
        k = 1.0 / c.metres_per_px
        poses = np.ascontiguousarray(poses, dtype=np.float64)
        cy, sy = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        centre = np.array([c.size_px / 2.0, float(c.ego_row_px)])
        if fused if fused is not None else _blas_is_fma():
            return rk.affines(poses, cy, sy, k, centre)
        a = np.zeros((poses.shape[0], 2, 3))
        a[:, 0, 0], a[:, 0, 1] = sy * k, -cy * k
        a[:, 1, 0], a[:, 1, 1] = -cy * k, -sy * k
        xy = np.ascontiguousarray(poses[:, :2])[:, :, None]
        a[:, :, 2] = centre - (a[:, :, :2] @ xy)[:, :, 0]
        return a


def _node_pixels_numpy(
    a: np.ndarray, args: _BatchArgs
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``rk.node_pixels`` by numpy's batched matmul: one BLAS call per node and part, as
    ``render``'s (for a BLAS that does not round as the fused kernels assume)."""
    poses, size, boxes, box_mask, mask, paths, past, plan = args
    m, n, t = paths.shape[0], paths.shape[1], paths.shape[2]
    lin, off = a[:, :, :2].transpose(0, 2, 1), a[:, None, :, 2]

    def px(xy: np.ndarray) -> np.ndarray:
        if xy.shape[1] == 0:
            return np.zeros(xy.shape, np.int64)
        return np.rint(np.ascontiguousarray(xy) @ lin + off).astype(np.int32).astype(np.int64)

    ego_box = np.empty((m, 5))
    ego_box[:, :3] = poses
    ego_box[:, 3], ego_box[:, 4] = size
    clean = np.where(box_mask[:, :, None], boxes, 0.0)
    return (
        px(np.where(mask[:, :, None, None], paths, 0.0).reshape(m, n * t, 2)).reshape(
            m, n, t, 2
        ),
        px(_box_corners_batch(clean).reshape(m, n * 4, 2)).reshape(m, n, 4, 2),
        px(_box_corners_batch(ego_box)),
        px(past),
        px(np.broadcast_to(plan, (m, *plan.shape[1:]))),
    )


@functools.cache
def _blas_is_fma() -> bool:
    """Whether numpy's small matmuls here round as the fused kernels assume.

    OpenBLAS's FMA kernels compute ``[K, 2] @ [2, 2]`` as ``fma(y, a1, x a0)`` and the
    2x2 gemv as ``fma(x, a0, y a1)``; :mod:`envs._render_kernels` repeats that. Another
    BLAS (or CPU) may round otherwise; then ``render_batch`` uses numpy's batched matmul
    (slower, the same BLAS calls as ``render``).
    """
    rng = np.random.default_rng(0)
    poses = np.stack([rng.uniform(-200, 200, 64), rng.uniform(-200, 200, 64),
                      rng.uniform(-4, 4, 64)], axis=1)  # fmt: skip
    r = IntentionRenderer()
    a = np.stack([r.world_to_image(*p) for p in poses])
    if not np.array_equal(a, r.world_to_image_batch(poses, fused=True)):
        return False
    xy = rng.uniform(-300, 300, (64, 9, 2))
    want = np.stack([xy[j] @ a[j, :, :2].T + a[j, :, 2] for j in range(64)])
    return bool(np.array_equal(rk.to_px_float(xy, a), want))


def _box_corners(boxes: np.ndarray) -> np.ndarray:
    """``envs.geometry.box_corners`` of a few boxes ``[N, len(Box)]`` -> ``[N, 4, 2]``.

    The same float operations in the same order, per box in Python floats (``math.cos`` is
    the same libm function as ``np.cos``), without the numpy call overhead that made the
    corners of two boxes cost more than the rest of the image.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    out = np.empty((boxes.shape[0], 4, 2))
    for i, (x, y, yaw, length, width) in enumerate(boxes.tolist()):
        c, s = math.cos(yaw), math.sin(yaw)
        hl, hw = 0.5 * length, 0.5 * width
        ux, uy = hl * c, hl * s  # half length along the heading
        nx, ny = hw * -s, hw * c  # half width along the left normal
        out[i] = (
            (x + ux + nx, y + uy + ny),
            (x - ux + nx, y - uy + ny),
            (x - ux - nx, y - uy - ny),
            (x + ux - nx, y + uy - ny),
        )
    return out


def _segment_value(seg: int, t: int) -> int:
    """Value of the exo path segment ending at step ``seg`` of ``t``: fading with time."""
    return int(255 - 155 * seg / max(t - 1, 1))


@functools.cache
def _segment_values(t: int) -> np.ndarray:
    """``[t]`` :func:`_segment_value` of each step (index 0 unused)."""
    return np.array([_segment_value(k, t) for k in range(t)], np.int64)


def _box_corners_batch(boxes: np.ndarray) -> np.ndarray:
    """:func:`_box_corners` of ``boxes [..., len(Box)]`` -> ``[..., 4, 2]``, compiled.

    The same float operations in the same order (``np.cos`` equals ``math.cos``), so the
    corners, and the pixels they round to, are the same.
    """
    flat = np.ascontiguousarray(boxes, dtype=np.float64).reshape(-1, boxes.shape[-1])
    corners = rk.box_corners(flat, np.cos(flat[:, 2]), np.sin(flat[:, 2]))
    return corners.reshape(*boxes.shape[:-1], 4, 2)


class _BatchArgs(NamedTuple):
    poses: np.ndarray  # [m, 3]
    size: tuple[float, float]
    boxes: np.ndarray  # [m, N, 5]
    box_mask: np.ndarray  # [m, N] bool: boxes drawn
    path_mask: np.ndarray  # [m, N] bool: paths drawn
    paths: np.ndarray  # [m, N, T, 2]
    past: np.ndarray  # [m, H', 2]
    plan: np.ndarray  # [1, P, 2]


def _shaped(name: str, value: object, shape: tuple[int | None, ...]) -> np.ndarray:
    """``value`` as a float array of ``shape`` (None: any size); ValueError naming it."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(arr.shape, shape, strict=True)
    ):
        dims = ", ".join("*" if d is None else str(d) for d in shape)
        raise ValueError(f"{name} must have shape [{dims}], got {list(arr.shape)}")
    return arr


def _batch_args(
    ego_poses: object,
    ego_size: object,
    exo_boxes: object,
    exo_mask: object,
    exo_paths: object,
    ego_past: object,
    ego_now: object,
    ego_plan: object,
) -> _BatchArgs:
    """Checked, padded arrays of :meth:`IntentionRenderer.render_batch`'s arguments.

    Absent exo boxes are drawn by nobody (``box_mask`` False), absent paths have T = 0; the
    per-node past is the shared past with ``ego_now`` appended.
    """
    poses = _shaped("ego_poses", ego_poses, (None, 3))
    m = poses.shape[0]
    size_arr = _shaped("ego_size", ego_size, (2,))
    size = (float(size_arr[0]), float(size_arr[1]))
    n = None
    if exo_boxes is not None:
        boxes = _shaped("exo_boxes", exo_boxes, (m, None, 5))
        n = boxes.shape[1]
    if exo_paths is not None:
        paths = _shaped("exo_paths", exo_paths, (m, n, None, 2))
        n = paths.shape[1]
    else:
        paths = np.zeros((m, 0 if n is None else n, 0, 2))
    n = paths.shape[1]
    if exo_boxes is None:
        boxes = np.zeros((m, n, 5))
    if exo_mask is None:
        mask = np.ones((m, n), bool)
    else:
        mask = np.asarray(exo_mask)
        if mask.shape != (m, n) or mask.dtype != np.bool_:
            raise ValueError(
                f"exo_mask must be a bool array of shape [{m}, {n}], got "
                f"{mask.dtype} {list(mask.shape)}"
            )
    box_mask = mask if exo_boxes is not None else np.zeros((m, n), bool)
    past = np.zeros((0, 2)) if ego_past is None else _shaped("ego_past", ego_past, (None, 2))
    past_b = np.broadcast_to(past, (m, *past.shape))
    if ego_now is not None:
        now = _shaped("ego_now", ego_now, (m, 2))
        past_b = np.concatenate([past_b, now[:, None, :]], axis=1)
    plan = np.zeros((0, 2)) if ego_plan is None else _shaped("ego_plan", ego_plan, (None, 2))
    past_b = np.ascontiguousarray(past_b)
    return _BatchArgs(poses, size, boxes, box_mask, mask, paths, past_b, plan[None])
