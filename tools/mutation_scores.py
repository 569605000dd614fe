"""Per-module mutation scores from mutmut's state in ``mutants/`` (docs/mutation-testing.md).

``python -m tools.mutation_scores`` prints one table row per mutated module; ``--survivors`` also lists each
surviving mutant's name (``mutmut show NAME`` gives its diff). It reads mutmut's ``.meta`` files, so it also
works while a run is going on (mutants not yet tried count as ``pending``). ``--pending MODULE`` prints the names
of that module's mutants without a result, one a line: ``mutmut run NAME...`` tries exactly those, so a run of one
module at a time can be stopped and resumed (docs/mutation-testing.md). ``--sample N --pending MODULE`` prints
instead a seeded random sample of N of the module's mutants (whatever their result): run alone, their table row
is the sample's score.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from collections import Counter
from pathlib import Path

from mutmut.stats import status_by_exit_code


def _read_meta(meta_path: Path, tries: int = 5) -> dict:
    for _ in range(tries - 1):  # a running mutmut rewrites the file: read it again until it is whole
        try:
            return json.loads(meta_path.read_text())
        except json.JSONDecodeError:
            time.sleep(0.5)
    return json.loads(meta_path.read_text())


def module_counts(meta_path: Path) -> tuple[Counter, list[str]]:
    exit_codes = _read_meta(meta_path)["exit_code_by_key"]
    counts = Counter("pending" if code is None else status_by_exit_code[code] for code in exit_codes.values())
    survivors = sorted(name for name, code in exit_codes.items() if code is not None
                       and status_by_exit_code[code] in ("survived", "no tests"))
    return counts, survivors


def pending(meta_path: Path) -> list[str]:
    """The mutants of one module that have no result yet."""
    return sorted(name for name, code in _read_meta(meta_path)["exit_code_by_key"].items() if code is None)


def sample(meta_path: Path, size: int, seed: int) -> list[str]:
    """``size`` of one module's mutants drawn at random (the first of a seeded shuffle of all, by name): a
    larger size with the same seed extends the sample."""
    names = sorted(_read_meta(meta_path)["exit_code_by_key"])
    random.Random(seed).shuffle(names)
    return names[:size]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mutants-dir", type=Path, default=Path("mutants"))
    parser.add_argument("--survivors", action="store_true", help="list the surviving mutants' names")
    parser.add_argument("--pending", metavar="MODULE", help="print the names of MODULE's (livemap/map.py) mutants "
                        "that have no result yet, one a line")
    parser.add_argument("--sample", type=int, metavar="N", help="with --pending: N of the module's mutants drawn "
                        "at random (seeded), whatever their result, instead")
    parser.add_argument("--seed", type=int, default=25, help="the sample's seed (default 25)")
    args = parser.parse_args(argv)
    if args.pending is not None:
        meta = args.mutants_dir / f"{args.pending}.meta"
        if not meta.is_file():
            print(f"no mutants of {args.pending} under {args.mutants_dir}/ (is it in [tool.mutmut] only_mutate, and "
                  "has `mutmut run` generated them?)", file=sys.stderr)
            return 2
        print("\n".join(pending(meta) if args.sample is None else sample(meta, args.sample, args.seed)))
        return 0
    metas = sorted(args.mutants_dir.glob("**/*.py.meta"))
    if not metas:
        print(f"no mutmut results under {args.mutants_dir}/ (run `make mutation` first)", file=sys.stderr)
        return 2
    print("| module | mutants | killed | timeout | survived | no tests | pending | score |")
    print("|---|---|---|---|---|---|---|---|")
    listed = []
    for meta in metas:
        counts, survivors = module_counts(meta)
        total = sum(counts.values())
        if not total:
            continue
        tried = total - counts["pending"] - counts["skipped"]
        caught = counts["killed"] + counts["timeout"]
        score = f"{100 * caught / tried:.1f}%" if tried else "-"
        module = meta.relative_to(args.mutants_dir).as_posix().removesuffix(".meta")
        print(f"| {module} | {total} | {counts['killed']} | {counts['timeout']} | {counts['survived']} | "
              f"{counts['no tests']} | {counts['pending']} | {score} |")
        listed += survivors
    if args.survivors:
        print("\n".join(["", *listed]) if listed else "\nno survivors")
    return 0


if __name__ == "__main__":
    sys.exit(main())
