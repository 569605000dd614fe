"""Re-identification evaluation of object features on ``livemap trace export-crops`` output (torch-free).

The question the matcher asks (paper, "Object Matching") is: given a new detection, which stored view of
the same class is the same physical object? We answer it offline on identity-labelled crops: each query
crop ranks every *candidate* crop of its class by feature distance and we score where the true matches
land (rank-1 accuracy, mean average precision). Two features are compared on the same queries:

* the VAE encoder (``livemap.features.VaeEncoder``, the shipped ONNX file): squared Euclidean distance of
  the latent means (the ranking is the same as for the Euclidean distance);
* the paper's baseline: ORB descriptors (``OrbExtractor``) compared with ``orb_distance``.

Protocols (why two): a crop's neighbours in its own frame are different objects by construction, so the
query's frame is never a candidate. ``any_view``: true matches are the same object in any other frame
(another vehicle, or the same vehicle at another time), the matcher's everyday case (tracking). The
``cross_vehicle`` protocol is the multi-view case the paper stresses: true matches are the same object seen
by *another vehicle*; views of the query's object from its own vehicle are removed from the candidates
(they would be easy near-duplicates, "junk" in the Market-1501 sense), other objects stay as distractors.
``min_gap_s`` does the same for ``any_view`` within a time window (neighbouring frames are near-copies).
A query counts only if it has a true match *and* a distractor of its class: with one object of a class
in view every ranking is perfect and would only inflate the scores.

Ties (ORB gives 1.0 to every pair without descriptors, common on small crops) are broken in one fixed,
seeded random order, so a feature that cannot tell candidates apart scores chance rather than whatever
the CSV order favours.

The CSV reader here (:func:`read_crops_csv`) is shared with the VAE's training dataset (``models.vae``),
so both read ``crops.csv`` with the same checks and the same error messages (file and line).
"""

from __future__ import annotations

import argparse
import csv
import logging
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from livemap.classes import CLASS_NAMES
from livemap.features import OrbExtractor, VaeEncoder, orb_distance
from livemap.trace import write_json_atomic
from models.crops import CROPS_CSV, CROPS_CSV_COLUMNS

_log = logging.getLogger("livemap.models.reid")

PROTOCOLS = ("any_view", "cross_vehicle")
DEFAULT_MAX_QUERIES = 500


class CropsCsvError(ValueError):
    """``crops.csv`` (or a crop it names) is malformed; the message names the file and the line."""


@dataclass(frozen=True)
class CropRecord:
    """One row of ``crops.csv``: a crop of one object in one frame."""

    path: Path  # absolute path of the PNG
    object_id: int
    cls: str
    vehicle_id: str
    frame_index: int
    t_s: float
    box_px: tuple[float, float, float, float]  # u0, v0, u1, v1 of the object's box in the frame
    visible_fraction: float
    distance_m: float
    csv_path: Path  # where the row came from, for error messages
    line: int  # 1-based line of the row in csv_path


_INT_COLUMNS = ("object_id", "frame_index")
_FLOAT_COLUMNS = ("t_s", "u0", "v0", "u1", "v1", "visible_fraction", "distance_m")


def _parse_number(text: str, column: str, where: str, kind: type) -> Any:
    try:
        value = kind(text)
    except ValueError:
        what = "an integer" if kind is int else "a number"
        raise CropsCsvError(f"{where}: column {column!r}: {text!r} is not {what}") from None
    if kind is float and not math.isfinite(value):
        raise CropsCsvError(f"{where}: column {column!r}: {text!r} is not a finite number")
    return value


def read_crops_csv(crops_dir: str | Path) -> list[CropRecord]:
    """The rows of ``<crops_dir>/crops.csv`` (written by ``tools.export.export_crops``), checked.

    Every problem is a :class:`CropsCsvError` naming the file and the 1-based line: a header that lacks a
    column, a row with the wrong number of fields, a number that does not parse (or is not finite), an
    unknown class, an empty ``file``, or a ``file`` that escapes the folder. An empty CSV (header only)
    is an error too, since nothing downstream can use it. Crop files are not opened here (see
    :func:`read_crop`), so a listing is cheap.
    """
    root = Path(crops_dir)
    csv_path = root / CROPS_CSV
    if not csv_path.is_file():
        raise FileNotFoundError(f"{csv_path}: no crops.csv (make one with `livemap trace export-crops`)")
    root_abs = root.resolve()
    records: list[CropRecord] = []
    with open(csv_path, newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        try:
            header = next(reader)
        except StopIteration:
            raise CropsCsvError(f"{csv_path}, line 1: empty file, expected the header "
                                f"{','.join(CROPS_CSV_COLUMNS)}") from None
        missing = [c for c in CROPS_CSV_COLUMNS if c not in header]
        if missing:
            raise CropsCsvError(f"{csv_path}, line 1: header lacks column(s) {', '.join(missing)} "
                                f"(expected {','.join(CROPS_CSV_COLUMNS)})")
        col = {name: header.index(name) for name in CROPS_CSV_COLUMNS}
        for row in reader:
            where = f"{csv_path}, line {reader.line_num}"
            if not row:  # a blank line
                continue
            if len(row) != len(header):
                raise CropsCsvError(f"{where}: {len(row)} fields, the header has {len(header)}")
            values = {name: row[i] for name, i in col.items()}
            numbers = {name: _parse_number(values[name], name, where, int) for name in _INT_COLUMNS}
            numbers.update({name: _parse_number(values[name], name, where, float) for name in _FLOAT_COLUMNS})
            if values["cls"] not in CLASS_NAMES:
                raise CropsCsvError(f"{where}: column 'cls': unknown class {values['cls']!r} "
                                    f"(expected one of {', '.join(CLASS_NAMES)})")
            if not values["file"] or not values["vehicle_id"]:
                raise CropsCsvError(f"{where}: columns 'file' and 'vehicle_id' must not be empty")
            path = (root / values["file"]).resolve()
            if root_abs not in path.parents:
                raise CropsCsvError(f"{where}: column 'file': {values['file']!r} is outside {root}")
            records.append(CropRecord(
                path=path, object_id=numbers["object_id"], cls=values["cls"], vehicle_id=values["vehicle_id"],
                frame_index=numbers["frame_index"], t_s=numbers["t_s"],
                box_px=(numbers["u0"], numbers["v0"], numbers["u1"], numbers["v1"]),
                visible_fraction=numbers["visible_fraction"], distance_m=numbers["distance_m"],
                csv_path=csv_path, line=reader.line_num))
    if not records:
        raise CropsCsvError(f"{csv_path}: no crops listed (header only)")
    return records


def read_crop(record: CropRecord) -> tuple[bytes, np.ndarray]:
    """The PNG's bytes (for content hashes) and the decoded crop, HxWx3 uint8 RGB."""
    where = f"{record.csv_path}, line {record.line}"
    try:
        data = record.path.read_bytes()
    except OSError as exc:
        raise CropsCsvError(f"{where}: crop {record.path} cannot be read ({exc.strerror})") from None
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None or bgr.ndim != 3 or bgr.shape[2] != 3:
        raise CropsCsvError(f"{where}: crop {record.path} is not a readable colour image")
    return data, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


# ---------------------------------------------------------------------------------------------- metrics


def ranking_metrics(distances: np.ndarray, positives: np.ndarray, tie_key: np.ndarray) -> tuple[float, float]:
    """``(rank1, average_precision)`` of one query over its candidates (1-D arrays of equal length).

    Candidates are sorted by ``distances`` ascending (NaN counts as ``inf``), ties by ``tie_key``.
    ``positives`` must hold at least one True.
    """
    d = np.where(np.isnan(distances), np.inf, distances)
    hits = positives[np.lexsort((tie_key, d))]
    ranks = np.flatnonzero(hits) + 1  # 1-based ranks of the true matches
    precision_at_hits = np.arange(1, len(ranks) + 1) / ranks
    return float(hits[0]), float(precision_at_hits.mean())


@dataclass
class _Labels:
    """Per-crop labels for vectorised candidate and true-match masks."""

    obj: np.ndarray
    cls: np.ndarray
    vehicle: np.ndarray
    frame: np.ndarray
    t_s: np.ndarray
    min_gap_s: float

    @classmethod
    def of(cls, records: Sequence[CropRecord], min_gap_s: float) -> _Labels:
        def codes(values: list) -> np.ndarray:
            index: dict = {}
            return np.array([index.setdefault(v, len(index)) for v in values], dtype=np.int64)

        return cls(obj=codes([r.object_id for r in records]), cls=codes([r.cls for r in records]),
                   vehicle=codes([r.vehicle_id for r in records]),
                   frame=codes([(r.vehicle_id, r.frame_index) for r in records]),
                   t_s=np.array([r.t_s for r in records], dtype=np.float64), min_gap_s=float(min_gap_s))

    def candidates(self, q: int, protocol: str) -> np.ndarray:
        """Bool mask of the crops query ``q`` is ranked against: its class, outside its frame, junk removed.

        Junk (neither match nor distractor): the query object's views from its own vehicle under
        ``cross_vehicle``, and those closer than ``min_gap_s`` in time under ``any_view``.
        """
        mask = (self.cls == self.cls[q]) & (self.frame != self.frame[q])
        own = (self.obj == self.obj[q]) & (self.vehicle == self.vehicle[q])
        if protocol == "cross_vehicle":
            mask &= ~own
        elif self.min_gap_s > 0:
            mask &= ~(own & (np.abs(self.t_s - self.t_s[q]) < self.min_gap_s))
        return mask

    def positives(self, q: int, protocol: str) -> np.ndarray:
        """Bool mask of the query's true matches: the candidates that are its object."""
        return (self.obj == self.obj[q]) & self.candidates(q, protocol)

    def eligible(self, q: int, protocol: str) -> bool:
        """A query scores something only with a true match and a distractor (a class with one object,
        or one object in view, would rank trivially)."""
        cand = self.candidates(q, protocol)
        same = self.obj == self.obj[q]
        return bool((cand & same).any() and (cand & ~same).any())


def _summarise(scores: list[tuple[float, float]]) -> dict[str, float | None]:
    if not scores:
        return {"rank1": None, "mAP": None}
    array = np.asarray(scores, dtype=np.float64)
    return {"rank1": float(array[:, 0].mean()), "mAP": float(array[:, 1].mean())}


# ------------------------------------------------------------------------------------------- evaluation


def evaluate_reid(
    crops_dir: str | Path,
    vae_path: str | Path,
    *,
    max_queries: int = DEFAULT_MAX_QUERIES,
    min_gap_s: float = 0.0,
    seed: int = 0,
    orb: OrbExtractor | None = None,
    providers: Sequence[Any] | None = ("CPUExecutionProvider",),
    progress: bool = True,
) -> dict[str, Any]:
    """Rank-1 and mAP of VAE and ORB features on ``crops_dir`` (export_crops output); a JSON-able dict.

    Up to ``max_queries`` queries per protocol are drawn (seeded) from the crops that have a true match
    and a distractor among their candidates; the two features are scored on the same queries.
    ``min_gap_s`` > 0 makes ``any_view`` skip the query object's own-vehicle views closer than that in
    time (at 10 fps the next frame is a near-duplicate); the default, 0, only excludes the query's frame. The result holds, per protocol (``any_view`` at the
    top level as ``vae``/``orb``/``chance``, ``cross_vehicle`` under its own key): query count and rank-1 /
    mAP of each feature and of chance (rank-1: the expected value; mAP: one random ranking); plus crop,
    object and candidate counts, bytes per object (VAE: ``latent_dim * 4``; ORB: measured mean of
    ``keypoints * 32``) and wall times. A protocol without eligible queries reports ``None`` scores.
    """
    if max_queries < 1:
        raise ValueError(f"max_queries must be >= 1, got {max_queries}")
    t0 = time.perf_counter()
    records = read_crops_csv(crops_dir)
    crops = [read_crop(r)[1] for r in tqdm(records, desc="read crops", unit="crop", disable=not progress)]
    labels = _Labels.of(records, min_gap_s)
    n = len(records)
    rng = np.random.default_rng(seed)
    tie_key = rng.permutation(n)  # one fixed random tie order
    random_scores = rng.random(n)  # a random "feature" for the chance mAP

    queries: dict[str, np.ndarray] = {}
    for protocol in PROTOCOLS:
        eligible = np.array([q for q in range(n) if labels.eligible(q, protocol)], dtype=np.int64)
        if len(eligible) > max_queries:
            eligible = rng.choice(eligible, size=max_queries, replace=False)
        queries[protocol] = np.sort(eligible)
    t_read = time.perf_counter()

    encoder = VaeEncoder(vae_path, providers=providers)
    features = encoder.extract(crops).astype(np.float64)
    t_vae = time.perf_counter()
    orb = orb or OrbExtractor()
    descriptors = [orb.describe(c) for c in tqdm(crops, desc="orb describe", unit="crop", disable=not progress)]
    t_orb = time.perf_counter()

    # Distance rows over the any_view candidates (a superset of the cross_vehicle ones), once per query.
    all_queries = sorted(set(queries["any_view"].tolist()) | set(queries["cross_vehicle"].tolist()))
    vae_rows: dict[int, np.ndarray] = {}
    orb_rows: dict[int, np.ndarray] = {}
    for q in tqdm(all_queries, desc="orb match", unit="query", disable=not progress):
        cand = labels.candidates(q, "any_view")
        diff = features - features[q]
        vae_rows[q] = np.einsum("ij,ij->i", diff, diff)  # squared L2; NaN ("no feature") ranks last
        row = np.full(n, np.inf)
        for j in np.flatnonzero(cand):
            row[j] = orb_distance(descriptors[q], descriptors[j])
        orb_rows[q] = row
    t_match = time.perf_counter()

    result: dict[str, Any] = {}
    for protocol in PROTOCOLS:
        scores: dict[str, list[tuple[float, float]]] = {"vae": [], "orb": [], "random": []}
        chance_rank1: list[float] = []
        candidates_per_query: list[int] = []
        per_class: dict[str, dict[str, list[float]]] = {}
        for q in queries[protocol].tolist():
            cand = labels.candidates(q, protocol)
            pos = labels.positives(q, protocol)[cand]
            keys = tie_key[cand]
            for name, dist in (("vae", vae_rows[q][cand]), ("orb", orb_rows[q][cand]),
                               ("random", random_scores[cand])):
                scores[name].append(ranking_metrics(dist, pos, keys))
            chance_rank1.append(float(pos.mean()))
            candidates_per_query.append(int(cand.sum()))
            entry = per_class.setdefault(records[q].cls, {"vae": [], "orb": []})
            entry["vae"].append(scores["vae"][-1][0])
            entry["orb"].append(scores["orb"][-1][0])
        chance = _summarise(scores["random"])
        if chance_rank1:
            chance["rank1"] = float(np.mean(chance_rank1))
        result[protocol] = {
            "queries": len(queries[protocol]),
            "mean_candidates_per_query": float(np.mean(candidates_per_query)) if candidates_per_query else 0.0,
            "vae": _summarise(scores["vae"]),
            "orb": _summarise(scores["orb"]),
            "chance": chance,
            "rank1_per_class": {c: {"queries": len(v["vae"]), "vae": float(np.mean(v["vae"])),
                                    "orb": float(np.mean(v["orb"]))} for c, v in sorted(per_class.items())},
        }

    orb_bytes = np.array([len(d) * d.shape[1] for d in descriptors], dtype=np.float64)
    any_view = result.pop("any_view")
    return {
        "crops_dir": str(Path(crops_dir).resolve()),
        "vae_path": str(Path(vae_path).resolve()),
        "vae_version": encoder.version,
        "crops": n,
        "objects": len(np.unique(labels.obj)),
        "vehicles": len(np.unique(labels.vehicle)),
        "max_queries": max_queries,
        "min_gap_s": min_gap_s,
        "seed": seed,
        "protocol": "any_view",
        **any_view,
        "cross_vehicle": result["cross_vehicle"],
        "bytes_per_object": {"vae": encoder.feature_nbytes, "orb": float(orb_bytes.mean()),
                             "orb_no_keypoints_fraction": float((orb_bytes == 0).mean())},
        "wall_s": {"read": round(t_read - t0, 3), "vae_extract": round(t_vae - t_read, 3),
                   "orb_describe": round(t_orb - t_vae, 3), "match": round(t_match - t_orb, 3)},
    }


# -------------------------------------------------------------------------------------------------- CLI


def _fmt(value: float | None) -> str:
    return "  n/a" if value is None else f"{value:.3f}"


def format_report(report: dict[str, Any]) -> str:
    """A short human-readable table of :func:`evaluate_reid`'s result."""
    head = (f"{report['crops']} crops, {report['objects']} objects, {report['vehicles']} vehicles; "
            f"VAE {report['vae_version']}")
    lines = [head]
    for name, block in (("any_view", report), ("cross_vehicle", report["cross_vehicle"])):
        lines.append(f"{name}: {block['queries']} queries, {block['mean_candidates_per_query']:.0f} candidates each")
        for feature in ("vae", "orb", "chance"):
            lines.append(f"  {feature:<7} rank-1 {_fmt(block[feature]['rank1'])}  mAP {_fmt(block[feature]['mAP'])}")
    b = report["bytes_per_object"]
    lines.append(f"bytes/object: VAE {b['vae']}, ORB {b['orb']:.0f} (no keypoints on "
                 f"{100 * b['orb_no_keypoints_fraction']:.0f}% of crops)")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m models.reid",
                                     description="Re-identification of VAE vs ORB features on export-crops output.")
    parser.add_argument("--crops", required=True, type=Path, help="folder written by `livemap trace export-crops`")
    parser.add_argument("--vae", required=True, type=Path, help="VAE encoder ONNX file")
    parser.add_argument("--json", type=Path, help="write the full result here")
    parser.add_argument("--max-queries", type=int, default=DEFAULT_MAX_QUERIES)
    parser.add_argument("--min-gap-s", type=float, default=0.0,
                        help="any_view: ignore the query object's own-vehicle views closer than this in time")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        report = evaluate_reid(args.crops, args.vae, max_queries=args.max_queries, min_gap_s=args.min_gap_s,
                               seed=args.seed,
                               progress=not args.no_progress)
    except (ValueError, FileNotFoundError) as exc:  # CropsCsvError, ModelError: messages name the file
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(format_report(report))
    if args.json:
        write_json_atomic(args.json, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
