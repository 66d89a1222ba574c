"""Filling short gaps in a series: one rule inside it, the rule at its ends chosen by the caller.

A gap is a run of missing (non-finite) values. An interior gap of at most ``max_run`` values is
filled by linear interpolation between its two neighbours, linear in the values' ``positions``
(their indices unless given). A gap at the start or the end follows the edge rule: ``"leave"``
keeps it missing; ``"hold"`` gives one of at most ``max_run`` values the nearest known value, as
:func:`numpy.interp` holds its end values. Longer gaps, and a series without a known value, stay
as they are, for the caller to fill otherwise or report.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]
EdgeRule = Literal["leave", "hold"]
EDGE_RULES: tuple[EdgeRule, ...] = ("leave", "hold")


def missing_runs(values: ArrayLike) -> list[tuple[int, int]]:
    """The runs of non-finite values of ``values`` (shape (n,)), in order, as (start, stop)
    index pairs, ``stop`` exclusive."""
    bad = ~np.isfinite(np.asarray(values, dtype=np.float64))
    edges = np.diff(np.concatenate(([0], bad.astype(np.int8), [0])))
    starts = np.flatnonzero(edges == 1).tolist()
    stops = np.flatnonzero(edges == -1).tolist()
    return list(zip(starts, stops, strict=True))


def fill_short_gaps(
    values: ArrayLike,
    max_run: int,
    *,
    edges: EdgeRule,
    positions: ArrayLike | None = None,
) -> tuple[Array, int]:
    """Fill the gaps of ``values`` of at most ``max_run`` values (see the module docstring).

    Takes ``values`` of shape (n,) (NaN or infinite: missing), ``max_run`` >= 0 values, the edge
    rule ``edges``, and optionally ``positions`` of shape (n,), increasing (e.g. UTC seconds).
    Returns a new float64 array of shape (n,) and the number of values filled; known values are
    unchanged. Raises ValueError on a wrong shape, a negative ``max_run`` or an unknown rule.
    """
    out = np.array(values, dtype=np.float64)
    if out.ndim != 1:
        raise ValueError(f"gaps: values must be one-dimensional, got shape {out.shape}")
    if max_run < 0:
        raise ValueError(f"gaps: max_run must be >= 0, got {max_run}")
    if edges not in EDGE_RULES:
        raise ValueError(f"gaps: edges must be one of {EDGE_RULES}, got {edges!r}")
    x = np.arange(out.size) if positions is None else np.asarray(positions)
    if x.shape != out.shape:
        raise ValueError(f"gaps: positions have shape {x.shape}, values {out.shape}")
    n = out.size
    filled = 0
    for start, stop in missing_runs(out):
        if stop - start > max_run:
            continue
        if 0 < start and stop < n:
            before, after = start - 1, stop
            out[start:stop] = np.interp(x[start:stop], [x[before], x[after]],
                                        [out[before], out[after]])
        elif edges == "leave" or (start == 0 and stop == n):
            continue
        else:
            out[start:stop] = out[stop] if start == 0 else out[start - 1]
        filled += stop - start
    return out, filled
