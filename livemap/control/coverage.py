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


INSIDE, SAME, APART = "inside", "same", "apart"  # how circle j bears on circle i's boundary (besides arcs)


def _boundary_relation(ci, ri: float, cj, rj: float):
    """What of circle i's boundary lies in circle j: ``INSIDE`` (all of it), ``SAME`` (j is i: the circle first
    in a set keeps its boundary), ``APART`` (none: apart, or j inside i) or the angular intervals it covers."""
    dx, dy = cj[0] - ci[0], cj[1] - ci[1]
    d = math.hypot(dx, dy)
    if d <= rj - ri:  # i inside j (or equal to it)
        return SAME if d == 0.0 and rj == ri else INSIDE
    if d >= ri + rj or d <= ri - rj:
        return APART
    phi = math.atan2(dy, dx)
    half = math.acos(max(-1.0, min(1.0, (d * d + ri ** 2 - rj ** 2) / (2 * d * ri))))
    start = (phi - half) % TWO_PI
    end = start + 2 * half
    return [(start, TWO_PI), (0.0, end - TWO_PI)] if end > TWO_PI else [(start, end)]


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


class CircleSet:
    """Circles whose pairwise geometry (which pairs touch, and the arcs of each one's boundary inside the other)
    is computed once, for the exact area of the union of any subset: the pruning weighs many subsets of one
    layout. ``neighbours[i]``: the circles that may overlap i."""

    def __init__(self, centres_m, radii_m):
        self.c, self.r = c, r = _as_circles(centres_m, radii_m)
        self.neighbours: list[set[int]] = [set() for _ in range(len(c))]
        self._relations: list[list[tuple[int, object]]] = [[] for _ in range(len(c))]
        points, radii = c.tolist(), r.tolist()
        for i, j in _neighbour_pairs(c, r).tolist():
            self.neighbours[i].add(j)
            self.neighbours[j].add(i)
            for a, b in ((i, j), (j, i)):
                relation = _boundary_relation(points[a], radii[a], points[b], radii[b]) if radii[a] > 0 else APART
                if relation is not APART:
                    self._relations[a].append((b, relation))

    def __len__(self) -> int:
        return len(self.c)

    def area_m2(self, members=None) -> float:
        """The union's area of ``members`` (indices; default all). Between identical circles the first in
        ``members`` keeps its boundary."""
        r = self.r
        order = range(len(r)) if members is None else members
        position = {}
        for i in order:
            if r[i] > 0 and i not in position:
                position[i] = len(position)
        area = 0.0
        for i, at in position.items():
            intervals: list[tuple[float, float]] = []
            for j, relation in self._relations[i]:
                pj = position.get(j)
                if pj is None:
                    continue
                if relation is SAME:
                    if pj > at:
                        continue
                    break
                if relation is INSIDE:
                    break
                intervals += relation
            else:
                x, y, rad = self.c[i, 0], self.c[i, 1], r[i]
                for a, b in _free_arcs(intervals):
                    # (1/2) * integral over the arc of (x dy - y dx), x = cx + R cos t, y = cy + R sin t
                    area += 0.5 * (rad * rad * (b - a) + x * rad * (math.sin(b) - math.sin(a))
                                   + y * rad * (math.cos(a) - math.cos(b)))
        return area


def union_area_m2(centres_m, radii_m) -> float:
    """The exact area of the union of circles (m^2)."""
    return CircleSet(centres_m, radii_m).area_m2()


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
