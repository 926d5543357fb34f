"""Compiled (numba) rasteriser of a batch of intention images, the fast twin of ``render``.

:meth:`envs.render.IntentionRenderer.render_batch` draws many node images in one call. Its
reference is :meth:`envs.render.IntentionRenderer.render` (cv2) called once per node; these
kernels redo cv2's integer drawing algorithms so that the images are the same pixel for
pixel (``tests/envs/test_render_batch.py`` holds them equal):

- :func:`draw_line` is ``cv2.line`` with thickness 1 and ``LINE_8`` on integer end points:
  ``clipLine`` (int64, the intersection with the image border truncated toward zero in
  double precision) then the 8-connected ``LineIterator`` walked from the left end point.
- :func:`fill_polys` is ``cv2.fillPoly`` of several polygons in one call (``LINE_8``,
  shift 0): ``CollectPolyEdges`` draws every edge with :func:`draw_line` and keeps the
  non-horizontal ones as 16.16 fixed-point edges (clipped ones re-anchored at their clipped
  end points), then ``FillEdgeCollection`` fills, row by row, between pairs of the edges
  sorted by x (even-odd: overlapping polygons cancel inside, their outlines stay).
- :func:`warp_static` is ``cv2.warpAffine(..., INTER_NEAREST, BORDER_CONSTANT)`` of the
  cached static raster. The OpenCV build in use hands it to Intel IPP, whose source pixel
  is the inverse map evaluated in double precision and rounded half up; away from exact
  ties that is exactly what cv2 returns. Where any source coordinate of an image lies within
  :data:`TIE_EPS` of a tie (yaw a multiple of 45 degrees and positions on a 1/8 m grid, for
  example) the rounding of the last bits decides, so the kernel flags the image and the
  caller warps that one with cv2 itself (measured: no other pixel differs).
- :func:`affines`, :func:`node_pixels` (:func:`to_px`, :func:`box_corners`) repeat
  ``render``'s float operations (world -> image maps, box corners, ``np.rint`` of the
  transformed points).
  numpy's 2x2 matmuls go to OpenBLAS, whose FMA kernels round each element once per
  product pair; the kernels use the same ``fma`` (``render_batch`` checks that once and
  otherwise transforms with numpy's own batched matmul). This matters at exact ties, which
  the ego box meets in every image (its front and back are 4.5 px from the ego's row).

:func:`render_nodes` draws in ``render``'s order (paths far future first, then boxes; past,
plan, ego box), so later values overwrite earlier ones exactly as there.
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

XY_SHIFT = 16  # cv2's fixed-point fraction bits in the polygon filler
XY_ONE = 1 << XY_SHIFT
TIE_EPS = 1e-7  # px: a source coordinate this close to k + 1/2 defers the image to cv2
# Float flags that keep every operation exactly rounded (no reassociation, no contraction)
# but let LLVM vectorise min / max.
_EXACT_FAST = {"nnan", "ninf", "nsz"}


@intrinsic
def fma(typingctx, a, b, c):  # type: ignore[no-untyped-def]
    """``a * b + c`` rounded once (LLVM's ``llvm.fma.f64``), as OpenBLAS's FMA kernels."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        d = ir.DoubleType()
        fn = builder.module.declare_intrinsic("llvm.fma", [d], ir.FunctionType(d, [d, d, d]))
        return builder.call(fn, args)

    return sig, codegen


@njit(cache=True)
def affines(poses: np.ndarray, cos: np.ndarray, sin: np.ndarray, k: float,
            centre: np.ndarray) -> np.ndarray:  # fmt: skip
    """``[m, 2, 3]`` world -> image maps: ``IntentionRenderer.world_to_image`` per pose.

    ``a[:, :2] @ (x, y)`` is numpy's 2x2 gemv, which OpenBLAS computes as
    ``fma(x, a_i0, y * a_i1)``; ``cos``, ``sin`` of the yaws come from numpy.
    """
    m = poses.shape[0]
    a = np.zeros((m, 2, 3))
    for j in range(m):
        x, y = poses[j, 0], poses[j, 1]
        a[j, 0, 0], a[j, 0, 1] = sin[j] * k, -cos[j] * k
        a[j, 1, 0], a[j, 1, 1] = -cos[j] * k, -sin[j] * k
        for i in range(2):
            a[j, i, 2] = centre[i] - fma(x, a[j, i, 0], y * a[j, i, 1])
    return a


@njit(cache=True, inline="always")
def _corners(
    x: float, y: float, c: float, s: float, length: float, width: float, out: np.ndarray
) -> None:
    """``render``'s ``_box_corners`` of one box into ``out [4, 2]``: the same float ops."""
    hl, hw = 0.5 * length, 0.5 * width
    ux, uy = hl * c, hl * s
    nx, ny = hw * -s, hw * c
    out[0, 0], out[0, 1] = x + ux + nx, y + uy + ny
    out[1, 0], out[1, 1] = x - ux + nx, y - uy + ny
    out[2, 0], out[2, 1] = x - ux - nx, y - uy - ny
    out[3, 0], out[3, 1] = x + ux - nx, y + uy - ny


@njit(cache=True)
def box_corners(boxes: np.ndarray, cos: np.ndarray, sin: np.ndarray) -> np.ndarray:
    """``render``'s ``_box_corners`` of ``boxes [K, len(Box)]`` -> ``[K, 4, 2]``, bit for bit.

    The same float operations in the same order; ``cos``, ``sin`` of the yaws from numpy.
    """
    out = np.empty((boxes.shape[0], 4, 2))
    for i in range(boxes.shape[0]):
        b = boxes[i]
        _corners(b[0], b[1], cos[i], sin[i], b[3], b[4], out[i])
    return out


@njit(cache=True, inline="always")
def _px(a: np.ndarray, x: float, y: float, out: np.ndarray) -> None:
    """One point's pixel under the map ``a [2, 3]``, as :func:`to_px`."""
    for i in range(2):
        out[i] = np.int32(np.rint(fma(y, a[i, 1], x * a[i, 0]) + a[i, 2]))


@njit(cache=True)
def node_pixels(
    a: np.ndarray,
    paths: np.ndarray,
    path_mask: np.ndarray,
    boxes: np.ndarray,
    box_mask: np.ndarray,
    box_cos: np.ndarray,
    box_sin: np.ndarray,
    poses: np.ndarray,
    size: tuple[float, float],
    pose_cos: np.ndarray,
    pose_sin: np.ndarray,
    past: np.ndarray,
    plan: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every pixel :func:`render_nodes` needs, as ``render`` rounds them (:func:`to_px`).

    Args:
        a: ``[m, 2, 3]`` maps (:func:`affines`); paths ``[m, N, T, 2]`` with path_mask
            ``[m, N]``; boxes ``[m, N, len(Box)]`` with box_mask and the yaws' box_cos,
            box_sin ``[m, N]``; poses ``[m, 3]``, the ego's size and pose_cos, pose_sin;
            past ``[m, H', 2]``; plan ``[P, 2]``.
    Returns:
        ``(exo [m, N, T, 2], boxes [m, N, 4, 2], ego box [m, 4, 2], past [m, H', 2],
        plan [m, P, 2])`` int64; masked entries 0.
    """
    m, n, t = paths.shape[0], paths.shape[1], paths.shape[2]
    exo_px = np.zeros((m, n, t, 2), np.int64)
    box_px = np.zeros((m, n, 4, 2), np.int64)
    ego_px = np.empty((m, 4, 2), np.int64)
    past_px = np.empty((m, past.shape[1], 2), np.int64)
    plan_px = np.empty((m, plan.shape[0], 2), np.int64)
    corners = np.empty((4, 2))
    for j in range(m):
        aj = a[j]
        for i in range(n):
            if path_mask[j, i]:
                for k in range(t):
                    _px(aj, paths[j, i, k, 0], paths[j, i, k, 1], exo_px[j, i, k])
            if box_mask[j, i]:
                b = boxes[j, i]
                _corners(b[0], b[1], box_cos[j, i], box_sin[j, i], b[3], b[4], corners)
                for k in range(4):
                    _px(aj, corners[k, 0], corners[k, 1], box_px[j, i, k])
        _corners(poses[j, 0], poses[j, 1], pose_cos[j], pose_sin[j], size[0], size[1], corners)
        for k in range(4):
            _px(aj, corners[k, 0], corners[k, 1], ego_px[j, k])
        for k in range(past.shape[1]):
            _px(aj, past[j, k, 0], past[j, k, 1], past_px[j, k])
        for k in range(plan.shape[0]):
            _px(aj, plan[k, 0], plan[k, 1], plan_px[j, k])
    return exo_px, box_px, ego_px, past_px, plan_px


@njit(cache=True)
def to_px_float(xy: np.ndarray, a: np.ndarray) -> np.ndarray:
    """:func:`to_px` before rounding: ``xy[j] @ a[j, :, :2].T + a[j, :, 2]`` ``[m, K, 2]``."""
    m, n = xy.shape[0], xy.shape[1]
    out = np.empty((m, n, 2))
    for j in range(m):
        for p in range(n):
            x, y = xy[j, p, 0], xy[j, p, 1]
            for i in range(2):
                out[j, p, i] = fma(y, a[j, i, 1], x * a[j, i, 0]) + a[j, i, 2]
    return out


@njit(cache=True)
def to_px(xy: np.ndarray, a: np.ndarray) -> np.ndarray:
    """``rint(xy[j] @ a[j, :, :2].T + a[j, :, 2])`` as int64 ``[m, K, 2]``, bit for bit.

    numpy's ``[K, 2] @ [2, 2]`` (K >= 2) is an OpenBLAS gemm whose every element is
    ``fma(y, a_i1, x * a_i0)``; ``render`` rounds with ``np.rint`` (half to even).
    """
    m, n = xy.shape[0], xy.shape[1]
    out = np.empty((m, n, 2), np.int64)
    for j in range(m):
        for p in range(n):
            x, y = xy[j, p, 0], xy[j, p, 1]
            for i in range(2):
                out[j, p, i] = np.int32(np.rint(fma(y, a[j, i, 1], x * a[j, i, 0]) + a[j, i, 2]))
    return out


@njit(cache=True, inline="always")
def _tdiv(a: int, b: int) -> int:
    """C++ integer division (truncation toward zero)."""
    q = abs(a) // abs(b)
    return q if (a >= 0) == (b >= 0) else -q


@njit(cache=True, inline="always")
def _outcode(x: int, y: int, right: int, bottom: int) -> int:
    return (x < 0) + (x > right) * 2 + (y < 0) * 4 + (y > bottom) * 8


@njit(cache=True)
def clip_line(
    w: int, h: int, x1: int, y1: int, x2: int, y2: int
) -> tuple[bool, int, int, int, int]:
    """``cv::clipLine(Size2l, Point2l&, Point2l&)``: ``(inside, x1, y1, x2, y2)``.

    The end points come back modified even when the line misses the image, as in cv2
    (``CollectPolyEdges`` uses them).
    """
    right, bottom = w - 1, h - 1
    c1 = _outcode(x1, y1, right, bottom)
    c2 = _outcode(x2, y2, right, bottom)
    if (c1 & c2) == 0 and (c1 | c2) != 0:
        if c1 & 12:
            a = 0 if c1 < 8 else bottom
            x1 += int(float(a - y1) * float(x2 - x1) / float(y2 - y1))
            y1 = a
            c1 = (x1 < 0) + (x1 > right) * 2
        if c2 & 12:
            a = 0 if c2 < 8 else bottom
            x2 += int(float(a - y2) * float(x2 - x1) / float(y2 - y1))
            y2 = a
            c2 = (x2 < 0) + (x2 > right) * 2
        if (c1 & c2) == 0 and (c1 | c2) != 0:
            if c1:
                a = 0 if c1 == 1 else right
                y1 += int(float(a - x1) * float(y2 - y1) / float(x2 - x1))
                x1 = a
                c1 = 0
            if c2:
                a = 0 if c2 == 1 else right
                y2 += int(float(a - x2) * float(y2 - y1) / float(x2 - x1))
                x2 = a
                c2 = 0
    return (c1 | c2) == 0, x1, y1, x2, y2


@njit(cache=True, inline="always")
def draw_line(img: np.ndarray, x1: int, y1: int, x2: int, y2: int, val: int) -> None:
    """``cv2.line(img, (x1, y1), (x2, y2), val, 1, LINE_8)`` on a 2-D uint8 image."""
    h, w = img.shape
    if not (0 <= x1 < w and 0 <= x2 < w and 0 <= y1 < h and 0 <= y2 < h):
        inside, x1, y1, x2, y2 = clip_line(w, h, x1, y1, x2, y2)
        if not inside:
            return
    dx = x2 - x1
    dy = y2 - y1
    if dx < 0:  # walked from the left end point
        dx, dy, x1, y1 = -dx, -dy, x2, y2
    sy = 1
    if dy < 0:
        dy, sy = -dy, -1
    x, y = x1, y1
    if dy > dx:  # mostly vertical: y steps every pixel, x when the error goes negative
        err, plus, minus = dy - 2 * dx, 2 * dy, -2 * dx
        for _ in range(dy + 1):
            img[y, x] = val
            step = err < 0
            err += minus + (plus if step else 0)
            y += sy
            x += 1 if step else 0
    else:
        err, plus, minus = dx - 2 * dy, 2 * dx, -2 * dy
        for _ in range(dx + 1):
            img[y, x] = val
            step = err < 0
            err += minus + (plus if step else 0)
            x += 1
            y += sy if step else 0


@njit(cache=True)
def fill_polys(img: np.ndarray, pts: np.ndarray, val: int, scratch: np.ndarray) -> None:
    """``cv2.fillPoly(img, list(pts), val)`` (``LINE_8``, shift 0) of ``pts [K, V, 2]`` int.

    All K polygons are one edge collection, as in one cv2 call: overlaps fill even-odd.
    ``scratch``: int64 ``[5, >= K V]`` work space.
    """
    h, w = img.shape
    k, nv = pts.shape[0], pts.shape[1]
    ey0, ey1, ex, edx, xs = scratch[0], scratch[1], scratch[2], scratch[3], scratch[4]
    n = 0
    for p in range(k):
        x0, y0 = np.int64(pts[p, nv - 1, 0]), np.int64(pts[p, nv - 1, 1])
        for i in range(nv):
            x1, y1 = np.int64(pts[p, i, 0]), np.int64(pts[p, i, 1])
            draw_line(img, x0, y0, x1, y1, val)
            # Edge end points, re-anchored at the clipped ones when the edge leaves the image.
            c0x, c0y, c1x, c1y = x0, y0, x1, y1
            if not (0 <= x0 < w and 0 <= x1 < w and 0 <= y0 < h and 0 <= y1 < h):
                _, t0x, t0y, t1x, t1y = clip_line(w, h, x0, y0, x1, y1)
                if t0y != t1y:
                    c0y, c1y = t0y, t1y
                c0x, c1x = t0x, t1x
            if y0 != y1:
                dxe = _tdiv((c1x - c0x) << XY_SHIFT, c1y - c0y)
                if y0 < y1:
                    ey0[n], ey1[n] = y0, y1
                    ex[n] = (c0x << XY_SHIFT) + (y0 - c0y) * dxe
                else:
                    ey0[n], ey1[n] = y1, y0
                    ex[n] = (c1x << XY_SHIFT) + (y1 - c1y) * dxe
                edx[n] = dxe
                n += 1
            x0, y0 = x1, y1
    if n < 2:
        return
    y_lo, y_hi = ey0[0], ey1[0]
    for i in range(1, n):
        y_lo = min(y_lo, ey0[i])
        y_hi = max(y_hi, ey1[i])
    for y in range(max(y_lo, 0), min(y_hi, h)):
        m = 0
        for i in range(n):  # the active edges' x on this row, insertion-sorted
            if ey0[i] <= y < ey1[i]:
                xv = ex[i] + (y - ey0[i]) * edx[i]
                j = m
                while j > 0 and xs[j - 1] > xv:
                    xs[j] = xs[j - 1]
                    j -= 1
                xs[j] = xv
                m += 1
        for q in range(0, m - 1, 2):
            xa = (xs[q] + XY_ONE - 1) >> XY_SHIFT
            xb = xs[q + 1] >> XY_SHIFT
            if xa < w and xb >= 0:
                for xx in range(max(xa, 0), min(xb, w - 1) + 1):
                    img[y, xx] = val


@njit(cache=True, fastmath=_EXACT_FAST)
def warp_static(out: np.ndarray, padded: np.ndarray, minv: np.ndarray, eps: float) -> bool:
    """Nearest-neighbour warp by the inverse map ``minv [6]`` into ``out [S, S, 3]``.

    Channel 0 gets the warp, channels 1 and 2 zeros (the canvas of the dynamic parts).

    ``padded`` is the raster with a one-pixel ring of the border value around it. Source
    pixel of image pixel (col x, row y): ``floor(v + 1/2)`` of ``v = (x M0 + y M1) + M2``
    (column) and ``(x M3 + y M4) + M5`` (row), in double; one outside the raster reads the
    ring. Returns False when a coordinate lies within ``eps`` of a tie (the caller then
    warps with cv2).
    """
    ph, pw = padded.shape
    flat = padded.ravel()
    oh, ow = out.shape[0], out.shape[1]
    cx = np.empty(ow)
    cy = np.empty(ow)
    for x in range(ow):
        cx[x] = float(x) * minv[0]
        cy[x] = float(x) * minv[3]
    idx = np.empty(ow, np.uint32)
    hi_x, hi_y = float(pw - 2), float(ph - 2)
    ties = 0
    for y in range(oh):
        bx = float(y) * minv[1]
        by = float(y) * minv[4]
        for x in range(ow):  # branch-free, so that it vectorises
            hx = ((cx[x] + bx) + minv[2]) + 0.5
            hy = ((cy[x] + by) + minv[5]) + 0.5
            fx = np.floor(hx)
            fy = np.floor(hy)
            dx = hx - fx
            dy = hy - fy
            ties += (dx < eps) | (dx > 1.0 - eps) | (dy < eps) | (dy > 1.0 - eps)
            gx = min(max(fx, -1.0), hi_x) + 1.0
            gy = min(max(fy, -1.0), hi_y) + 1.0
            idx[x] = np.uint32(gy * pw + gx)
        for x in range(ow):
            out[y, x, 0] = flat[idx[x]]
            out[y, x, 1] = 0
            out[y, x, 2] = 0
    return ties == 0


@njit(cache=True, inline="always")
def _invert(a: np.ndarray, r: np.ndarray, minv: np.ndarray) -> None:
    """``minv [6]``: the inverse of ``a [2, 3] @ r [3, 3]`` as ``cv::warpAffine`` takes it.

    (The last bits of this rounding only matter at ties, which defer the node to cv2.)
    """
    w = np.empty((2, 3))
    for i in range(2):
        for c in range(3):
            w[i, c] = a[i, 0] * r[0, c] + a[i, 1] * r[1, c] + a[i, 2] * r[2, c]
    m0, m1, m2 = w[0, 0], w[0, 1], w[0, 2]
    m3, m4, m5 = w[1, 0], w[1, 1], w[1, 2]
    d = m0 * m4 - m1 * m3
    d = 1.0 / d if d != 0.0 else 0.0
    minv[0], minv[1], minv[3], minv[4] = m4 * d, m1 * -d, m3 * -d, m0 * d
    minv[2] = -minv[0] * m2 - minv[1] * m5
    minv[5] = -minv[3] * m2 - minv[4] * m5


@njit(cache=True)
def warp_static_batch(
    images: np.ndarray, padded: np.ndarray, a: np.ndarray, raster_to_world: np.ndarray,
    eps: float,
) -> np.ndarray:  # fmt: skip
    """cv2.warpAffine of the raster into channel 0 of ``images [m, S, S, 3]``, zeros in 1, 2.

    Node j's map from raster pixels to image pixels is ``a[j] @ raster_to_world``
    (``a [m, 2, 3]``). Returns ``ok [m]`` bool (False: a tie, warp that one with cv2).
    """
    m = images.shape[0]
    ok = np.empty(m, np.bool_)
    minv = np.empty(6)
    for j in range(m):
        _invert(a[j], raster_to_world, minv)
        ok[j] = warp_static(images[j], padded, minv, eps)
    return ok


@njit(cache=True)
def _draw_node(
    img: np.ndarray,
    exo_px: np.ndarray,
    exo_mask: np.ndarray,
    seg_values: np.ndarray,
    box_px: np.ndarray,
    box_mask: np.ndarray,
    past_px: np.ndarray,
    plan_px: np.ndarray,
    ego_px: np.ndarray,
    values: np.ndarray,
    sel: np.ndarray,
    scratch: np.ndarray,
) -> None:
    """Channels 1 and 2 of one node's ``img [S, S, 3]`` (zeros so far), in render's order.

    The arrays are the node's rows of :func:`render_nodes`'; ``sel``, ``scratch``: work space.
    """
    n, t = exo_px.shape[0], exo_px.shape[1]
    exo = img[:, :, 1]
    for seg in range(t - 1, 0, -1):
        v = seg_values[seg]
        for a in range(n):
            if exo_mask[a]:
                p, q = exo_px[a, seg - 1], exo_px[a, seg]
                draw_line(exo, p[0], p[1], q[0], q[1], v)
    k = 0
    for a in range(n):
        if box_mask[a]:
            sel[k] = box_px[a]
            k += 1
    if k:
        fill_polys(exo, sel[:k], values[0], scratch)
    ego = img[:, :, 2]
    for i in range(1, past_px.shape[0]):
        draw_line(ego, past_px[i - 1, 0], past_px[i - 1, 1], past_px[i, 0], past_px[i, 1],
                  values[1])  # fmt: skip
    for i in range(1, plan_px.shape[0]):
        draw_line(ego, plan_px[i - 1, 0], plan_px[i - 1, 1], plan_px[i, 0], plan_px[i, 1],
                  values[2])  # fmt: skip
    fill_polys(ego, ego_px[None], values[3], scratch)


@njit(cache=True)
def render_nodes(
    images: np.ndarray,
    padded: np.ndarray,
    a: np.ndarray,
    raster_to_world: np.ndarray,
    eps: float,
    exo_px: np.ndarray,
    exo_mask: np.ndarray,
    seg_values: np.ndarray,
    box_px: np.ndarray,
    box_mask: np.ndarray,
    past_px: np.ndarray,
    plan_px: np.ndarray,
    ego_px: np.ndarray,
    values: np.ndarray,
) -> np.ndarray:
    """The whole of each node's image: :func:`warp_static` then :func:`_draw_node`.

    One node at a time, so that its image is drawn while it is in cache.

    Args:
        images: ``[m, S, S, 3]`` uint8 out; a ``[m, 2, 3]`` world -> image maps.
        exo_px: ``[m, N, T, 2]`` int path pixels (col, row); exo_mask ``[m, N]`` bool:
            the paths drawn; box_mask ``[m, N]``: the boxes drawn.
        seg_values: ``[T]`` value of the segment ending at step t (index 0 unused).
        box_px: ``[m, N, 4, 2]`` exo box corners; past_px ``[m, H', 2]``;
            plan_px ``[m, P, 2]``; ego_px ``[m, 4, 2]``.
        values: ``(exo box, past, plan, ego box)`` values.
    Returns:
        ``ok [m]`` bool: False where the static layer met a tie (warp it with cv2).
    """
    m, n = exo_px.shape[0], exo_px.shape[1]
    ok = np.empty(m, np.bool_)
    minv = np.empty(6)
    sel = np.empty((n, 4, 2), np.int64)
    scratch = np.empty((5, 4 * max(n, 1)), np.int64)
    for j in range(m):
        _invert(a[j], raster_to_world, minv)
        ok[j] = warp_static(images[j], padded, minv, eps)
        _draw_node(images[j], exo_px[j], exo_mask[j], seg_values, box_px[j], box_mask[j],
                   past_px[j], plan_px[j], ego_px[j], values, sel, scratch)  # fmt: skip
    return ok
