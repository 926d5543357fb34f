"""The 84x84x3 intention image (paper Section III-A, Fig. 1).

The intention image is ego-centric: the ego sits near the bottom, heading up, and each
channel carries one kind of information so a CNN can tell them apart:

- channel 0, static costmap: road 0, sidewalk 120, obstacles and outside the map 255;
- channel 1, exo agents: their boxes 255 and their predicted paths fading along time;
- channel 2, the ego: its footprint 255, its planned path 200, its past path 100.

The static layer of a layout is rasterised once in world coordinates and cached; each image
warps it with one ``cv2.warpAffine`` and draws the dynamic parts on top.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from envs.geometry import box_corners
from envs.scenarios import FAMILIES, SurfaceKind, layout

STATIC_VALUES = {SurfaceKind.ROAD: 0, SurfaceKind.SIDEWALK: 120, SurfaceKind.OBSTACLE: 255}
OUTSIDE_VALUE = 255
EGO_PAST_VALUE, EGO_PLAN_VALUE, EGO_BOX_VALUE = 100, 200, 255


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
        ego_size: tuple[float, float] = (4.5, 1.8),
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
                val = int(255 - 155 * seg / max(t - 1, 1))
                for p in pix:
                    cv2.line(exo, tuple(p[seg - 1]), tuple(p[seg]), val, c.path_thickness_px)
        if exo_boxes is not None and len(exo_boxes):
            polys = self._to_px(a, _box_corners(exo_boxes).reshape(-1, 2)).reshape(-1, 4, 2)
            cv2.fillPoly(exo, list(polys), 255)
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
