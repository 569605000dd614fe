"""Coverage geometry for scheduling (the paper's C_i, e_ij and O_i): vehicles' coverage circles, the exact area
of their union, pairwise overlap ratios and the average overlap ratio (AoR).

The union's area is exact, by Green's theorem over the union's boundary: the boundary is made of the arcs of
each circle that no other circle covers, and the area is the sum over those arcs of (1/2) * integral of
(x dy - y dx). shapely would buffer each circle into a polygon (an approximation whose error depends on the
segment count, about 0.1% at its default 16 segments per quarter) and its unary union costs far more for a
thousand circles; here only circles that can touch are compared (a scipy k-d tree), so a layout of 1,000
vehicles costs its close pairs (``bench/bench_coverage.py``).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

TWO_PI = 2.0 * math.pi
SMALL_SET = 48  # circles compared pair by pair rather than through a k-d tree


def _as_circles(centres_m, radii_m) -> tuple[np.ndarray, np.ndarray]:
    c = np.asarray(centres_m, np.float64).reshape(-1, 2)
    r = np.broadcast_to(np.asarray(radii_m, np.float64), (len(c),)).astype(np.float64)
    if np.any(~np.isfinite(c)) or np.any(~np.isfinite(r)) or np.any(r < 0):
        raise ValueError("coverage circles need finite centres and non-negative radii")
    return c, r


def _neighbour_pairs(c: np.ndarray, r: np.ndarray) -> np.ndarray:
    """(P, 2) index pairs i < j of circles that may overlap (centre distance < r_i + r_j)."""
    if len(c) < 2:
        return np.zeros((0, 2), np.int64)
    if len(c) <= SMALL_SET:  # a neighbourhood: every pair costs less than building a tree
        i, j = np.triu_indices(len(c), 1)
        pairs = np.stack([i, j], axis=1)
    else:
        pairs = cKDTree(c).query_pairs(2.0 * float(r.max()), output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros((0, 2), np.int64)
    d = np.linalg.norm(c[pairs[:, 0]] - c[pairs[:, 1]], axis=1)
    return pairs[d < r[pairs[:, 0]] + r[pairs[:, 1]]]


def lens_area_m2(d_m, r1_m, r2_m) -> np.ndarray:
    """Area of the intersection of two circles with centre distance ``d_m`` (vectorised)."""
    d, r1, r2 = np.broadcast_arrays(*(np.asarray(v, np.float64) for v in (d_m, r1_m, r2_m)))
    out = np.zeros(d.shape)
    apart = d >= r1 + r2
    inside = d <= np.abs(r1 - r2)
    out[inside] = math.pi * np.minimum(r1, r2)[inside] ** 2
    m = ~(apart | inside)
    if np.any(m):
        dm, a, b = d[m], r1[m], r2[m]
        alpha = np.arccos(np.clip((dm ** 2 + a ** 2 - b ** 2) / (2 * dm * a), -1.0, 1.0))
        beta = np.arccos(np.clip((dm ** 2 + b ** 2 - a ** 2) / (2 * dm * b), -1.0, 1.0))
        out[m] = a ** 2 * (alpha - np.sin(2 * alpha) / 2) + b ** 2 * (beta - np.sin(2 * beta) / 2)
    return out


def _covered_intervals(i: int, others: np.ndarray, c: np.ndarray, r: np.ndarray) -> list[tuple[float, float]] | None:
    """Angular intervals of circle ``i``'s boundary inside any of ``others``; None: it is wholly covered."""
    intervals = []
    for j in others:
        delta = c[j] - c[i]
        d = math.hypot(delta[0], delta[1])
        if d <= r[j] - r[i]:  # i inside j (or equal to it: the lower index keeps its boundary)
            if d == 0.0 and r[j] == r[i] and j > i:
                continue
            return None
        if d >= r[i] + r[j] or d <= r[i] - r[j]:
            continue  # apart, or j inside i: no part of i's boundary in j
        phi = math.atan2(delta[1], delta[0])
        half = math.acos(max(-1.0, min(1.0, (d * d + r[i] ** 2 - r[j] ** 2) / (2 * d * r[i]))))
        start = (phi - half) % TWO_PI
        end = start + 2 * half
        if end > TWO_PI:
            intervals += [(start, TWO_PI), (0.0, end - TWO_PI)]
        else:
            intervals.append((start, end))
    return intervals


def _free_arcs(intervals: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """The complement in [0, 2 pi) of a union of intervals."""
    if not intervals:
        return [(0.0, TWO_PI)]
    intervals.sort()
    free, at = [], 0.0
    for start, end in intervals:
        if start > at:
            free.append((at, start))
        at = max(at, end)
    if at < TWO_PI:
        free.append((at, TWO_PI))
    return free


def union_area_m2(centres_m, radii_m) -> float:
    """The exact area of the union of circles (m^2)."""
    c, r = _as_circles(centres_m, radii_m)
    keep = r > 0
    c, r = c[keep], r[keep]
    neighbours: list[list[int]] = [[] for _ in range(len(c))]
    for i, j in _neighbour_pairs(c, r):
        neighbours[i].append(j)
        neighbours[j].append(i)
    area = 0.0
    for i in range(len(c)):
        intervals = _covered_intervals(i, np.array(neighbours[i], np.int64), c, r)
        if intervals is None:
            continue
        x, y, rad = c[i, 0], c[i, 1], r[i]
        for a, b in _free_arcs(intervals):
            # (1/2) * integral over the arc of (x dy - y dx), x = cx + R cos t, y = cy + R sin t
            area += 0.5 * (rad * rad * (b - a) + x * rad * (math.sin(b) - math.sin(a))
                           + y * rad * (math.cos(a) - math.cos(b)))
    return area


def overlap_ratios(centres_m, radii_m) -> np.ndarray:
    """(N, N) ``e_ij = |Ci n Cj| / |Ci u Cj|`` (the paper's graph edges; 0 on the diagonal)."""
    c, r = _as_circles(centres_m, radii_m)
    e = np.zeros((len(c), len(c)))
    pairs = _neighbour_pairs(c, r)
    if len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        inter = lens_area_m2(np.linalg.norm(c[i] - c[j], axis=1), r[i], r[j])
        union = math.pi * (r[i] ** 2 + r[j] ** 2) - inter
        ratio = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
        e[i, j] = e[j, i] = ratio
    return e


def average_overlap_ratios(centres_m, radii_m) -> np.ndarray:
    """The paper's AoR ``O_i = 1/|I| * sum_{j != i} e_ij`` for every vehicle."""
    e = overlap_ratios(centres_m, radii_m)
    return e.sum(axis=1) / max(len(e), 1)
