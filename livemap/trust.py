"""Who is wrong when vehicles' views of one object disagree (docs/design.md, "Hardening", trust): the majority of
the vehicles that see it. No map, no clock: ``judge`` takes one vehicle's view and the other vehicles' views of the
same object, all moved to one time, and says whether the view agrees, is outvoted, or is disputed.

A view's support is the number of views (its own included) within ``agree_m`` of it, one view per vehicle, each
vehicle one vote (their trust does not weigh the vote: a vote weighed by the trust it decides would let an early
liar keep its lead). The view agrees when no other view contradicts it, or when its support is larger than that
of every view that contradicts it; it is outvoted when some contradicting view has more support; on a tie (two
vehicles that disagree, with no third to say who is right) it is disputed: neither vehicle's trust moves, since
lowering both would let one liar drag an honest vehicle's weight down with its own.
"""

from __future__ import annotations

from collections.abc import Sequence

AGREED, OUTVOTED, DISPUTED = "agreed", "outvoted", "disputed"

Point = tuple[float, float, float]


def judge(view: Point, others: Sequence[Point], agree_m: float) -> str:
    """``AGREED``, ``OUTVOTED`` or ``DISPUTED`` for ``view`` against ``others`` (at least one)."""
    r2 = agree_m * agree_m
    points = [view, *others]

    def close(a: Point, b: Point) -> bool:
        return (a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 + (a[2] - b[2]) ** 2 <= r2

    support = [sum(close(p, q) for q in points) for p in points]
    rivals = [support[k] for k in range(1, len(points)) if not close(view, points[k])]
    if not rivals or support[0] > max(rivals):
        return AGREED
    return OUTVOTED if support[0] < max(rivals) else DISPUTED
