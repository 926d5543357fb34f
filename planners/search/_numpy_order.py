"""numpy's summation and sort order, in numba (for the bit-exact kernels of the search).

numpy sums a float array pairwise in blocks of 8 accumulators (``DOUBLE_pairwise_sum``),
``np.add.reduceat`` adds a segment's first element to the pairwise sum of the rest, and
``np.lexsort`` is stable. A compiled loop that adds in plain order differs in the last bits,
and a tree built from such sums differs from the numpy reference's. These functions
reproduce numpy's order so that ``planners.search._kernels`` builds the reference's tree
bit for bit (``tests/planners/test_despot_kernels.py`` checks them against numpy).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["numpy_reduceat_sum", "numpy_sum", "pairwise_sum", "sort_segment_by_key"]

_PW_BLOCK = 128  # numpy's PW_BLOCKSIZE
_FEW_KEYS = 16  # distinct observation keys sorted by insertion before falling back

_OPTS = {"cache": True, "error_model": "numpy"}


@njit(**_OPTS)
def pairwise_sum(a, lo, n, zero):
    """numpy's pairwise summation of ``a[lo:lo + n]`` (``DOUBLE_pairwise_sum``; with a
    float32 ``a`` and ``zero=np.float32(-0.0)``, ``FLOAT_pairwise_sum``: every partial sum
    stays in ``a``'s precision). ``zero`` (0.0 for numpy's float64 sums) starts the
    short (< 8 terms) sums."""
    if n < 8:
        res = zero
        for i in range(n):
            res += a[lo + i]
        return res
    if n <= _PW_BLOCK:
        r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
        r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
        i = 8
        end = n - n % 8
        while i < end:
            j = lo + i
            r0 += a[j]
            r1 += a[j + 1]
            r2 += a[j + 2]
            r3 += a[j + 3]
            r4 += a[j + 4]
            r5 += a[j + 5]
            r6 += a[j + 6]
            r7 += a[j + 7]
            i += 8
        res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
        while i < n:
            res += a[lo + i]
            i += 1
        return res
    n2 = n // 2
    n2 -= n2 % 8
    return pairwise_sum(a, lo, n2, zero) + pairwise_sum(a, lo + n2, n - n2, zero)


@njit(**_OPTS)
def numpy_sum(a, lo, n):
    """``a[lo:lo + n].sum()`` in numpy's order (the identity 0 plus the pairwise sum)."""
    return 0.0 + pairwise_sum(a, lo, n, 0.0)


@njit(**_OPTS)
def numpy_reduceat_sum(a, lo, n):
    """One segment of ``np.add.reduceat`` (first element plus the pairwise sum of the rest);
    ``n >= 1``."""
    return a[lo] + pairwise_sum(a, lo + 1, n - 1, 0.0)


@njit(**_OPTS)
def sort_segment_by_key(order, lo, hi, keys):
    """Stable sort of ``order[lo:hi]`` by ``keys[order[.]]`` (``np.lexsort``'s tie rule)."""
    n = hi - lo
    if n < 2:
        return
    distinct = np.empty(_FEW_KEYS, np.int64)
    counts = np.zeros(_FEW_KEYS, np.int64)
    nd = 0
    few = True
    for j in range(lo, hi):
        k = keys[order[j]]
        pos = 0
        while pos < nd and distinct[pos] < k:
            pos += 1
        if pos < nd and distinct[pos] == k:
            counts[pos] += 1
            continue
        if nd == _FEW_KEYS:
            few = False
            break
        for q in range(nd, pos, -1):
            distinct[q] = distinct[q - 1]
            counts[q] = counts[q - 1]
        distinct[pos] = k
        counts[pos] = 1
        nd += 1
    seg = order[lo:hi].copy()
    if not few:
        perm = np.argsort(keys[seg], kind="mergesort")
        for j in range(n):
            order[lo + j] = seg[perm[j]]
        return
    if nd == 1:
        return
    start = np.empty(nd, np.int64)
    acc = 0
    for q in range(nd):
        start[q] = acc
        acc += counts[q]
    for j in range(n):
        k = keys[seg[j]]
        pos = 0
        while distinct[pos] != k:
            pos += 1
        order[lo + start[pos]] = seg[j]
        start[pos] += 1
