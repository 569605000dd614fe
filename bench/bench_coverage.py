"""Coverage geometry for one scheduling decision: the exact union area, the overlap ratios and the AoR pruning
(HEAD's outer layer) for 50, 500 and 1,000 vehicles, beside shapely's polygon union of the same circles.

    .venv/bin/python bench/bench_coverage.py [--repeats 3]

Vehicles are spread uniformly over a square sized so that a vehicle has about the same number of neighbours
at every fleet size (the paper's density: 50 vehicles with 50 m circles on about 0.5 km x 0.5 km), and 50 on a
dense 200 m x 200 m.

The pruning ("schedule ms") before ``CircleSet`` (each subset's pairwise arcs recomputed at every step) and
after it, with the same masks, in interleaved runs on the shared 2-core machine under a varying load (so the
ratio is the measure; absolute times moved up to 10x with the load): 500 vehicles 1,786 -> 409 and 3,370 ->
838 ms, 1,000 vehicles 3,653 -> 1,021 and 4,525 -> 1,055 ms, 50 dense 849 -> 168 and 997 -> 175 ms; on a
quieter machine, 50 vehicles 54.7 -> 7.1 ms and 1,000 874.6 -> 198.0 ms.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import shapely
from shapely.geometry import Point

from livemap.control.coverage import overlap_ratios, union_area_m2
from livemap.control.scheduling import aor_schedule


def best_ms(fn, repeats: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, (time.perf_counter() - t0) * 1e3)
    return best, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print(f"{'vehicles':>8} {'side m':>6} {'union ms':>9} {'shapely ms':>10} {'ratio':>6} {'area rel. diff':>14} "
          f"{'e_ij ms':>8} {'schedule ms':>11} {'scheduled':>9}")
    # (vehicles, side of the square): the paper's density at three sizes, and 50 on 200 m x 200 m (about the
    # synthetic intersection's crowding, where D-HEAD's estimates put every vehicle)
    for n, side_m in ((50, 500.0), (500, 500.0 * np.sqrt(10)), (1000, 500.0 * np.sqrt(20)), (50, 200.0)):
        centres = rng.uniform(0, side_m, (n, 2))
        radii = np.full(n, 50.0)
        union_ms, area = best_ms(lambda: union_area_m2(centres, radii), args.repeats)
        shapely_ms, poly = best_ms(lambda: shapely.unary_union([Point(*c).buffer(50.0) for c in centres]).area,
                                   args.repeats)
        e_ms, _ = best_ms(lambda: overlap_ratios(centres, radii), args.repeats)
        schedule_ms, scheduled = best_ms(lambda: aor_schedule(centres, radii, 0.8), args.repeats)
        print(f"{n:>8} {side_m:>6.0f} {union_ms:>9.1f} {shapely_ms:>10.1f} {shapely_ms / union_ms:>6.2f} "
              f"{(area - poly) / area:>14.2e} {e_ms:>8.1f} {schedule_ms:>11.1f} {int(scheduled.sum()):>9}")


if __name__ == "__main__":
    main()
