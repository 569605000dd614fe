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
depends on k's neighbours alone; the layout's pairwise geometry is computed once (``CircleSet``).

``also_at``: further layouts of the same vehicles (their predicted positions, ``livemap.control.strict``) at
which the constraint must hold too, at ``also_beta``; the AoR is the first layout's.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from livemap.control.coverage import CircleSet, _as_circles, overlap_ratios


def aor_schedule(centres_m, radii_m, beta: float, stop_at_first_keep: bool = False, also_at: Sequence = (),
                 also_beta: float | None = None) -> np.ndarray:
    """A boolean mask of the scheduled vehicles (x_i = 1)."""
    for name, value in (("beta", beta), ("also_beta", beta if also_beta is None else also_beta)):
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"{name} must be in [0, 1], got {value}")
    c, r = _as_circles(centres_m, radii_m)
    n = len(c)
    scheduled = np.ones(n, bool)
    if n == 0:
        return scheduled
    layouts = [CircleSet(c, r)]
    for other in also_at:
        other = np.asarray(other, np.float64).reshape(-1, 2)
        if len(other) != n:
            raise ValueError(f"also_at: a layout of {len(other)} circles for {n} vehicles")
        layouts.append(CircleSet(other, r))
    e = overlap_ratios(c, r)
    aor_sum = e.sum(axis=1)  # sum over the scheduled j of e_ij (the 1/|I| factor does not change the order)
    covered = [layout.area_m2() for layout in layouts]
    floors = [(beta if k == 0 or also_beta is None else also_beta) * total - 1e-9 * max(total, 1.0)
              for k, total in enumerate(covered)]
    candidate = scheduled.copy()  # scheduled, and not yet found to be needed
    while candidate.any():
        k = int(np.argmax(np.where(candidate, aor_sum, -np.inf)))
        losses = []
        for layout, have, floor in zip(layouts, covered, floors):
            near = [j for j in layout.neighbours[k] if scheduled[j]]
            exclusive = layout.area_m2(near + [k]) - layout.area_m2(near)
            if have - exclusive < floor:  # k stays: without it the union would fall below beta of the whole
                break
            losses.append(exclusive)
        if len(losses) < len(layouts):
            if stop_at_first_keep:
                break
            candidate[k] = False
            continue
        scheduled[k] = candidate[k] = False
        covered = [have - loss for have, loss in zip(covered, losses)]
        aor_sum -= e[:, k]
    return scheduled
