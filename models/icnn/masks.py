"""Which sample windows lie wholly inside a boolean mask of the base grid (a training or
validation part), so that no measurement is read on both sides of a split."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

BoolArray = NDArray[np.bool_]


def window_inside(mask: BoolArray, starts: NDArray[np.int64], before: int, after: int) -> BoolArray:
    """True where ``mask[s - before : s + after + 1]`` is all True (False if out of range)."""
    m = np.asarray(mask, dtype=bool)
    s = np.asarray(starts, dtype=np.int64)
    cum = np.concatenate([[0], np.cumsum(m, dtype=np.int64)])
    lo, hi = s - before, s + after + 1
    ok = (lo >= 0) & (hi <= m.size)
    out = np.zeros(s.shape, dtype=bool)
    out[ok] = (cum[hi[ok]] - cum[lo[ok]]) == (before + after + 1)
    return out
