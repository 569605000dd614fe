"""Coverage geometry and the AoR pruning (HEAD's outer layer), against analytic cases, an independent polygon
union (shapely) and exhaustive search."""

import itertools
import math

import numpy as np
import pytest
import shapely
from shapely.geometry import Point

from livemap.control.coverage import average_overlap_ratios, lens_area_m2, overlap_ratios, union_area_m2
from livemap.control.scheduling import aor_schedule

# Two unit circles one radius apart: the lens is 2*acos(1/2) - (1/2)*sqrt(4 - 1) = 2*pi/3 - sqrt(3)/2.
LENS_UNIT_D1 = 2 * math.pi / 3 - math.sqrt(3) / 2


def test_analytic_unions():
    assert union_area_m2([[3.0, 4.0]], [2.0]) == pytest.approx(4 * math.pi, rel=1e-12)
    assert union_area_m2([[0, 0], [1, 0]], [1, 1]) == pytest.approx(2 * math.pi - LENS_UNIT_D1, rel=1e-12)
    assert union_area_m2([[0, 0], [5, 0]], [1, 2]) == pytest.approx(5 * math.pi, rel=1e-12)  # apart
    assert union_area_m2([[0, 0], [2, 0]], [1, 1]) == pytest.approx(2 * math.pi, rel=1e-12)  # tangent
    assert union_area_m2([[0, 0], [0.5, 0]], [3, 1]) == pytest.approx(9 * math.pi, rel=1e-12)  # nested
    assert union_area_m2([[1, 1]] * 3, [2, 2, 2]) == pytest.approx(4 * math.pi, rel=1e-12)  # identical
    assert union_area_m2([[0, 0], [9, 9]], [1, 0]) == pytest.approx(math.pi, rel=1e-12)  # a zero radius
    assert union_area_m2(np.zeros((0, 2)), []) == 0.0
    # Three unit circles in a row one apart: 3 circles - 2 lenses of neighbours + nothing shared by all three
    # (the outer two are tangent).
    assert union_area_m2([[0, 0], [1, 0], [2, 0]], 1.0) == pytest.approx(3 * math.pi - 2 * LENS_UNIT_D1, rel=1e-12)
    assert lens_area_m2(1.0, 1.0, 1.0) == pytest.approx(LENS_UNIT_D1, rel=1e-12)


def test_the_union_agrees_with_a_fine_polygon_union_on_random_layouts():
    rng = np.random.default_rng(3)
    for n in (5, 30, 120):
        centres = rng.uniform(0, 400, (n, 2))
        radii = rng.uniform(25, 75, n)
        ours = union_area_m2(centres, radii)
        theirs = shapely.unary_union([Point(*c).buffer(r, quad_segs=256) for c, r in zip(centres, radii)]).area
        # a 1024-gon per circle loses about 2*pi^3/(3*1024^2) ~ 2e-5 of its area
        assert ours == pytest.approx(theirs, rel=5e-5)
        assert ours > theirs  # the polygons are inscribed: always a little less


def test_overlap_ratios_and_aor():
    e = overlap_ratios([[0, 0], [1, 0], [10, 0]], [1, 1, 1])
    expected = LENS_UNIT_D1 / (2 * math.pi - LENS_UNIT_D1)
    assert e[0, 1] == e[1, 0] == pytest.approx(expected, rel=1e-12)
    assert e[0, 2] == e[1, 2] == 0.0 and np.all(np.diag(e) == 0)
    assert average_overlap_ratios([[0, 0], [1, 0], [10, 0]], [1, 1, 1]) == pytest.approx([expected / 3,
                                                                                          expected / 3, 0.0])
    assert overlap_ratios([[0, 0], [0, 0]], [2, 1])[0, 1] == pytest.approx(0.25)  # nested: pi / 4 pi


def _minimum_sets(centres, radii, beta):
    """Every smallest set whose union covers at least beta of the whole, by exhaustive search."""
    total = union_area_m2(centres, radii)
    n = len(centres)
    for size in range(1, n + 1):
        found = [set(s) for s in itertools.combinations(range(n), size)
                 if union_area_m2(centres[list(s)], radii[list(s)]) >= beta * total - 1e-9]
        if found:
            return found
    return [set(range(n))]


LAYOUTS = {
    # a platoon: five cars 10 m apart with 50 m circles, and one far away
    "platoon": (np.array([[0, 0], [10, 0], [20, 0], [30, 0], [40, 0], [300, 0]], float), np.full(6, 50.0)),
    # two clusters of three around two junctions
    "junctions": (np.array([[0, 0], [5, 5], [-5, 3], [200, 0], [204, -6], [196, 4]], float), np.full(6, 50.0)),
    # a grid of nine, 60 m apart
    "grid": (np.array([[x, y] for x in (0, 60, 120) for y in (0, 60, 120)], float), np.full(9, 50.0)),
    # heterogeneous radii: a big circle covering two small ones, and one apart
    "nested": (np.array([[0, 0], [10, 0], [-10, 5], [150, 0]], float), np.array([60.0, 20.0, 25.0, 40.0])),
}


@pytest.mark.parametrize("name", sorted(LAYOUTS))
@pytest.mark.parametrize("beta", [0.6, 0.8, 0.95])
def test_the_pruning_finds_a_minimum_set_on_hand_made_layouts(name, beta):
    centres, radii = LAYOUTS[name]
    scheduled = aor_schedule(centres, radii, beta)
    kept = set(np.flatnonzero(scheduled))
    total = union_area_m2(centres, radii)
    assert union_area_m2(centres[scheduled], radii[scheduled]) >= beta * total - 1e-6  # the constraint holds
    minimum = _minimum_sets(centres, radii, beta)
    if (name, beta) == ("grid", 0.8):
        # Greedy pruning is not set cover: the centre of a 3x3 grid overlaps most and goes first, after which
        # the optimum (the centre and the four corners) is out of reach. Measured: 6 kept against 5.
        assert (len(kept), minimum) == (6, [{0, 2, 4, 6, 8}])
    else:
        assert len(kept) == len(minimum[0]), (kept, minimum)
    # No vehicle left scheduled could go without breaking the constraint (the pruning ran to its end).
    for k in kept:
        rest = np.array(sorted(kept - {k}), int)
        assert union_area_m2(centres[rest], radii[rest]) < beta * total


def test_algorithm_1_as_written_stops_at_the_first_vehicle_it_must_keep():
    centres, radii = LAYOUTS["nested"]
    # The big circle (index 0) has the highest AoR and must stay; Algorithm 1 stops there with three vehicles
    # scheduled, though the big one alone covers 3600 / 5200 of the whole (>= 0.6).
    assert np.flatnonzero(aor_schedule(centres, radii, 0.6, stop_at_first_keep=True)).tolist() == [0, 1, 3]
    assert np.flatnonzero(aor_schedule(centres, radii, 0.6)).tolist() == [0]


def test_the_pruning_on_a_platoon_keeps_the_far_car_and_drops_the_overlapping_ones():
    centres, radii = LAYOUTS["platoon"]
    scheduled = aor_schedule(centres, radii, 0.8)
    assert scheduled[5]  # alone: its coverage is its own
    assert scheduled[:5].sum() < 5
    assert aor_schedule(centres, radii, 1.0).sum() >= 3  # beta 1: only fully covered circles may go
    assert aor_schedule(centres, radii, 0.0).sum() == 0 or aor_schedule(centres, radii, 0.0).sum() == 1
    with pytest.raises(ValueError, match="beta"):
        aor_schedule(centres, radii, 1.5)
