"""HEAD's outer layer (and D-HEAD's, on each vehicle's estimate): which vehicles offload, under the coverage
constraint (the paper's Algorithm 1, lines 3-11).

Start with every vehicle scheduled; repeatedly unschedule the scheduled vehicle with the highest average
overlap ratio (AoR) while the scheduled vehicles' union still covers at least ``beta`` of the union of all; a
vehicle whose removal would break the constraint is kept. Algorithm 1 then stops (``stop_at_first_keep``);
by default the pruning goes on with the next highest AoR until no vehicle can go, which reaches the paper's
stated aim (the intermediate graph with the fewest vertices that meets the constraint) where stopping does
not: a large circle covering small ones has the highest AoR and must stay, while the small ones it covers
could all go (``tests/test_coverage.py``, layout "nested"). The AoR is recomputed over the vehicles still
scheduled (each pruning step is one of the paper's intermediate graphs).
The union is updated locally: removing circle k loses only the area no other scheduled circle covers, which
depends on k's neighbours alone.
"""

from __future__ import annotations

import numpy as np

from livemap.control.coverage import _as_circles, _neighbour_pairs, overlap_ratios, union_area_m2


def aor_schedule(centres_m, radii_m, beta: float, stop_at_first_keep: bool = False) -> np.ndarray:
    """A boolean mask of the scheduled vehicles (x_i = 1)."""
    if not 0.0 <= beta <= 1.0:
        raise ValueError(f"beta must be in [0, 1], got {beta}")
    c, r = _as_circles(centres_m, radii_m)
    n = len(c)
    scheduled = np.ones(n, bool)
    if n == 0:
        return scheduled
    neighbours: list[set[int]] = [set() for _ in range(n)]
    for i, j in _neighbour_pairs(c, r):
        neighbours[i].add(int(j))
        neighbours[j].add(int(i))
    e = overlap_ratios(c, r)
    aor_sum = e.sum(axis=1)  # sum over the scheduled j of e_ij (the 1/|I| factor does not change the order)
    total = union_area_m2(c, r)
    covered = total
    floor = beta * total - 1e-9 * max(total, 1.0)
    candidate = scheduled.copy()  # scheduled, and not yet found to be needed
    while candidate.any():
        k = int(np.argmax(np.where(candidate, aor_sum, -np.inf)))
        near = [j for j in neighbours[k] if scheduled[j]]
        exclusive = union_area_m2(c[near + [k]], r[near + [k]]) - union_area_m2(c[near], r[near])
        if covered - exclusive < floor:  # k stays: without it the union would fall below beta of the whole
            if stop_at_first_keep:
                break
            candidate[k] = False
            continue
        scheduled[k] = candidate[k] = False
        covered -= exclusive
        aor_sum -= e[:, k]
    return scheduled
