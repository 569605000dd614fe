"""The live map: objects, location-aware matching (paper eq. 5), confidence-weighted combination (eq. 6),
expiry, versioned deltas, snapshots, and the vehicle-side replica.

Hot state lives in arrays indexed by slot (``_ObjectStore``), so matching a frame against a map of tens of
thousands of objects touches only the candidates: a k-d tree (scipy) over the objects' predicted positions
for a reference time, queried with a radius widened by how far any prediction can have moved since (the
fastest object times the time elapsed, plus the drift of objects updated since the build). The effective
gate is the smaller of the paper's 100 m and the distance beyond which the geo term alone exceeds the
new-object cost: a candidate further away could never be assigned, so leaving it out changes no result.

Matching is a pure function of the store and the frame, so a vehicle's replica (built from the deltas)
gives exactly the edge's answer at the same map version; that is what makes partition point 4 exact. The
one exception is a vehicle the edge has learnt a localisation offset for (``LiveMap.offsets_m``): the edge
moves its detections before matching, the vehicle does not know the offset, and its proposals are taken
only where they still lie within the gate of the objects they name (else the frame is re-matched).
"""

from __future__ import annotations

import heapq
import itertools
import math
from dataclasses import dataclass, field, replace
from typing import Iterable, Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from livemap.classes import CLASS_FOOTPRINT_M, CLASS_NAMES
from livemap.config import MapConfig, MatchingConfig
from livemap.trust import AGREED, DISPUTED, OUTVOTED, judge

FEATURE_NONE, FEATURE_LATENT, FEATURE_ORB = "none", "latent", "orb"
FEATURE_KINDS = (FEATURE_NONE, FEATURE_LATENT, FEATURE_ORB)
MAX_SPEED_MPS = 60.0  # velocity estimates are clamped to this: it bounds how far a prediction can move
_UNASSIGNABLE = 1e12

VERDICT_COUNTERS = {AGREED: "views_agreeing", OUTVOTED: "views_disagreeing", DISPUTED: "views_disputed"}


@dataclass(frozen=True)
class FrameObservations:
    """What matching and combination need from one frame: the output of the stages before them."""

    frame_id: str
    vehicle_id: str
    t_s: float
    class_ids: np.ndarray  # (N,) int
    positions_m: np.ndarray  # (N, 3) float32 world positions
    confidences: np.ndarray  # (N,) float32
    features: object = None  # (N, D) float32 latents (NaN rows: none), a list of ORB arrays, or None

    def __len__(self) -> int:
        return int(len(self.class_ids))


@dataclass(frozen=True)
class ObjectState:
    """One object as deltas and snapshots carry it."""

    id: int
    cls: int
    position_m: tuple[float, float, float]
    velocity_mps: tuple[float, float, float]
    confidence: float
    first_seen_s: float
    last_seen_s: float
    vehicles: tuple[str, ...]  # whose views were combined into it (a view that only named it is not counted)
    observations: int = 1  # detections combined into the object so far (what confirms it: ``reported_view``)
    new_feature: np.ndarray | None = None  # the feature this update stored: a latent (D,) or ORB set (K, 32)


@dataclass(frozen=True)
class Delta:
    version: int
    t_s: float
    frames: tuple[str, ...]
    changed: tuple[ObjectState, ...]
    removed: tuple[int, ...]


@dataclass(frozen=True)
class Snapshot:
    version: int
    t_s: float
    objects: tuple[ObjectState, ...]
    features: dict[int, list[np.ndarray]]  # object id -> stored features (latents or ORB sets), oldest first


@dataclass
class MatchResult:
    object_ids: list[int | None]  # per detection: the matched object, or None for a new one
    candidates: int = 0
    beyond_gate: int = 0  # matches beyond the gate, on looks (``beyond_gate_factor``)


class _ObjectStore:
    """Struct-of-arrays object state shared by the map and its replicas."""

    def __init__(self, config: MapConfig, feature_kind: str, latent_dim: int = 0):
        if feature_kind not in FEATURE_KINDS:
            raise ValueError(f"feature kind must be one of {FEATURE_KINDS}, got {feature_kind!r}")
        self.config = config
        self.feature_kind = feature_kind
        self.latent_dim = latent_dim
        self.class_scales_m = config.matching.scales_m()
        self.class_group = config.matching.group_ids()
        self.capacity = 0
        self.ids = np.zeros(0, np.int64)
        self.cls = np.zeros(0, np.int32)
        self.pos = np.zeros((0, 3))
        self.vel = np.zeros((0, 3))
        self.speed = np.zeros(0)
        self.t_pos = np.zeros(0)
        self.alive = np.zeros(0, bool)
        self.bank = np.zeros((0, config.max_features_per_object, max(latent_dim, 1)), np.float32)
        self.bank_count = np.zeros(0, np.int32)
        self.bank_next = np.zeros(0, np.int32)
        self.orb: list[list[np.ndarray]] = []
        self.seen_by: list[tuple[str, ...]] = []  # the vehicles whose views make each object (ObjectState.vehicles)
        self.slot_of: dict[int, int] = {}
        self._free: list[int] = []
        self._tree: cKDTree | None = None
        self._tree_slots = np.zeros(0, np.int64)
        self._indexed_pos = np.zeros((0, 3))
        self._unindexed: set[int] = set()
        self._drift_m = 0.0
        self._max_speed = 0.0  # of any alive object since the last index build: bounds predictions
        self._t_ref = 0.0  # the time the index's predicted positions are for

    # -- slots -------------------------------------------------------------------------------------

    def _grow(self) -> None:
        new = max(64, self.capacity * 2)
        extra = new - self.capacity
        k, d = self.bank.shape[1], self.bank.shape[2]
        self.ids = np.concatenate([self.ids, np.full(extra, -1, np.int64)])
        self.cls = np.concatenate([self.cls, np.zeros(extra, np.int32)])
        self.pos = np.concatenate([self.pos, np.zeros((extra, 3))])
        self.vel = np.concatenate([self.vel, np.zeros((extra, 3))])
        self.speed = np.concatenate([self.speed, np.zeros(extra)])
        self.t_pos = np.concatenate([self.t_pos, np.zeros(extra)])
        self.alive = np.concatenate([self.alive, np.zeros(extra, bool)])
        self.bank = np.concatenate([self.bank, np.zeros((extra, k, d), np.float32)])
        self.bank_count = np.concatenate([self.bank_count, np.zeros(extra, np.int32)])
        self.bank_next = np.concatenate([self.bank_next, np.zeros(extra, np.int32)])
        self._indexed_pos = np.concatenate([self._indexed_pos, np.zeros((extra, 3))])
        self.orb.extend([] for _ in range(extra))
        self.seen_by.extend(() for _ in range(extra))
        self._free.extend(range(new - 1, self.capacity - 1, -1))
        self.capacity = new

    def add(self, obj_id: int, cls: int, position, velocity, t_pos: float) -> int:
        if not self._free:
            self._grow()
        slot = self._free.pop()
        self.ids[slot], self.cls[slot] = obj_id, cls
        self.pos[slot], self.vel[slot], self.t_pos[slot] = position, velocity, t_pos
        self.speed[slot] = math.sqrt(sum(float(v) ** 2 for v in velocity))
        self._max_speed = max(self._max_speed, float(self.speed[slot]))
        self.alive[slot] = True
        self.bank_count[slot] = self.bank_next[slot] = 0
        self.orb[slot] = []
        self.seen_by[slot] = ()
        self.slot_of[obj_id] = slot
        self._unindexed.add(slot)
        return slot

    def remove(self, obj_id: int) -> None:
        slot = self.slot_of.pop(obj_id)
        self.alive[slot] = False
        self.ids[slot] = -1
        self.orb[slot] = []
        self._unindexed.discard(slot)
        self._free.append(slot)

    def move(self, slot: int, position, velocity, t_pos: float) -> None:
        self.pos[slot], self.vel[slot], self.t_pos[slot] = position, velocity, t_pos
        speed = math.sqrt(velocity[0] ** 2 + velocity[1] ** 2 + velocity[2] ** 2)
        self.speed[slot] = speed
        if speed > self._max_speed:
            self._max_speed = speed
        if slot not in self._unindexed:
            # How far its prediction for the index's reference time now lies from where the index has it.
            ahead = max(self._t_ref - t_pos, 0.0)
            ix, iy, iz = self._indexed_pos[slot].tolist()
            drift = math.sqrt((position[0] + velocity[0] * ahead - ix) ** 2 + (position[1] + velocity[1] * ahead - iy) ** 2
                              + (position[2] + velocity[2] * ahead - iz) ** 2)
            if drift > self._drift_m:
                self._drift_m = drift

    def add_feature(self, slot: int, feature) -> np.ndarray | None:
        """Append one view's feature to the object's bounded set; returns what was stored (a latent, or ORB
        descriptors), which the delta carries so that replicas hold the very same set."""
        if self.feature_kind == FEATURE_LATENT:
            f = np.asarray(feature, np.float32)
            if f.shape != (self.latent_dim,) or not np.all(np.isfinite(f)):
                return None
            k = self.bank.shape[1]
            self.bank[slot, self.bank_next[slot]] = f
            self.bank_next[slot] = (self.bank_next[slot] + 1) % k
            self.bank_count[slot] = min(self.bank_count[slot] + 1, k)
            return f
        if self.feature_kind == FEATURE_ORB and feature is not None and len(feature):
            desc = np.asarray(feature, np.uint8).reshape(-1, 32)
            views = self.orb[slot]
            views.append(desc)
            if len(views) > self.config.max_features_per_object:
                views.pop(0)
            return desc
        return None

    def views(self, slot: int) -> list[np.ndarray]:
        """Stored features of an object, oldest first: latents (D,) or ORB descriptor sets (K, 32)."""
        if self.feature_kind == FEATURE_LATENT:
            return list(self.latents(slot))
        if self.feature_kind == FEATURE_ORB:
            return [v.copy() for v in self.orb[slot]]
        return []

    def latents(self, slot: int) -> np.ndarray:
        """Stored latents of an object, oldest first."""
        count, nxt, k = int(self.bank_count[slot]), int(self.bank_next[slot]), self.bank.shape[1]
        order = [(nxt - count + i) % k for i in range(count)]
        return self.bank[slot, order].copy()

    # -- candidates --------------------------------------------------------------------------------

    def _predicted(self, slots: np.ndarray, t_s: float) -> np.ndarray:
        return self.pos[slots] + self.vel[slots] * np.maximum(t_s - self.t_pos[slots], 0.0)[:, None]

    def _rebuild_index(self, t_ref: float) -> None:
        """Index every alive object at its predicted position for ``t_ref``. A prediction for time t lies
        within max_speed * |t - t_ref| of that (the clamped prediction is 1-Lipschitz in time), so queries
        widen their radius by that, plus the drift of objects updated since."""
        slots = np.flatnonzero(self.alive)
        self._tree_slots = slots
        self._t_ref = t_ref
        indexed = self._predicted(slots, t_ref)
        # Unbalanced, uncompacted: builds twice as fast, and the tree is rebuilt often while queried little.
        self._tree = cKDTree(indexed, balanced_tree=False, compact_nodes=False) if len(slots) else None
        self._indexed_pos[slots] = indexed
        self._unindexed.clear()
        self._drift_m = 0.0
        self._max_speed = float(self.speed[slots].max()) if len(slots) else 0.0

    def candidates(self, points_m: np.ndarray, t_s: float, radius_m: float, use_index: bool = True):
        """Alive, unexpired slots whose predicted position at ``t_s`` lies within ``radius_m`` of any point;
        sorted by object id (so the answer does not depend on slot layout).

        Returns ``(slots, predicted, sq_dist)`` with the squared distances of every point to every slot.
        The index query widens the radius by the drift since the last build and by the farthest a
        prediction can have moved since the index's reference time, so it misses nothing brute force finds.
        """
        if not self.slot_of:
            return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((len(points_m), 0))
        min_seen = t_s - self.config.ttl_s
        if use_index:
            slack = self.config.index_slack_m
            if self._tree is None or self._drift_m > slack or len(self._unindexed) > 64 \
                    or self._max_speed * abs(t_s - self._t_ref) > slack:
                self._rebuild_index(t_s)
            reach = self._max_speed * abs(t_s - self._t_ref)
            slots = np.zeros(0, np.int64)
            if self._tree is not None:
                hits = self._tree.query_ball_point(points_m, radius_m + self._drift_m + reach)
                found = np.fromiter(itertools.chain.from_iterable(hits), np.int64)
                slots = self._tree_slots[np.unique(found)]
            if self._unindexed:
                # a slot freed and reused since the build is in the tree (as its old object) and unindexed
                slots = np.union1d(slots, np.fromiter(self._unindexed, np.int64))
            slots = slots[self.alive[slots]]
        else:
            slots = np.flatnonzero(self.alive)
        slots = slots[self.t_pos[slots] >= min_seen]
        pred = self._predicted(slots, t_s)
        diff = pred[None, :, :] - points_m[:, None, :]
        sq_dist = np.einsum("ijk,ijk->ij", diff, diff)
        keep = (sq_dist <= radius_m * radius_m).any(axis=0)
        slots, pred, sq_dist = slots[keep], pred[keep], sq_dist[:, keep]
        order = np.argsort(self.ids[slots], kind="stable")
        return slots[order], pred[order], sq_dist[:, order]


def effective_gate_m(config: MatchingConfig, scale_m: float = 1.0) -> float:
    """The paper's gate, or closer where the geo term alone already exceeds the new-object cost."""
    if config.geo_weight_per_m2 > 0:
        return min(config.gate_m, scale_m * math.sqrt(config.new_object_cost / config.geo_weight_per_m2))
    return config.gate_m


def _feature_distances(store: _ObjectStore, features, n: int, slots: np.ndarray) -> np.ndarray:
    """``(N, M)`` feature distance of each detection to each candidate: the squared latent distance (min over
    the stored views) or the ORB distance (0..1, min over the views); NaN where there is nothing to compare
    (no feature on either side, or features off)."""
    m = len(slots)
    if store.feature_kind == FEATURE_NONE or features is None or m == 0 or n == 0:
        return np.full((n, m), np.nan)
    if store.feature_kind == FEATURE_LATENT:
        from livemap.features import latent_sq_distances

        bank = store.bank[slots]
        mask = np.arange(bank.shape[1])[None, :] < store.bank_count[slots][:, None]
        dist = latent_sq_distances(np.asarray(features, np.float32), bank, mask)
        return np.where(np.isfinite(dist), dist, np.nan)
    from livemap.features import orb_distance

    dist = np.full((n, m), np.nan)
    for i, desc in enumerate(features):
        if desc is None or not len(desc):
            continue
        for j, slot in enumerate(slots):
            views = store.orb[slot]
            if views:
                dist[i, j] = min(orb_distance(desc, v) for v in views)
    return dist


def _feature_weight(store: _ObjectStore, config: MatchingConfig) -> float:
    return config.vae_weight if store.feature_kind == FEATURE_LATENT else config.orb_weight


def match_frame(store: _ObjectStore, obs: FrameObservations, config: MatchingConfig,
                use_index: bool = True) -> MatchResult:
    """Assign a frame's detections to map objects: gate, predict, location-aware cost, Hungarian, threshold.

    Where a detection has several candidates inside the gate, or a candidate several detections, the
    assignment also weighs how much worse each pair looks than the detection's best-looking candidate
    (``feature_decides_weight`` x the feature cost above that row's least): location alone cannot tell
    those apart. The threshold against ``new_object_cost`` is on the location-aware cost without that
    term, so it never turns a match into a new object.

    Beyond the gate, up to ``beyond_gate_factor`` times it, a detection may still join an object that looks
    like it (feature distance within the re-identification limits, ``map.reid_max_*``) and that no view of
    its vehicle's makes (``ObjectState.vehicles``): two vehicles' estimates of one object differ by more than
    the gate when one of them is mislocalised, while a vehicle's own views of an object move alike (its own
    track jumping that far is most often another object). Such a pair costs ``new_object_cost`` (no more than the worst pair inside
    the gate); between contested candidates the look decides as inside the gate. ``LiveMap`` names the
    object with such a view without moving it, and learns the vehicle's offset where others agree."""
    n = len(obs)
    if n == 0:
        return MatchResult([])
    class_ids = np.asarray(obs.class_ids)
    scales = store.class_scales_m[class_ids]
    beyond = config.beyond_gate_factor if store.feature_kind != FEATURE_NONE and obs.features is not None else 1.0
    gate = effective_gate_m(config, float(scales.max()))
    points = np.asarray(obs.positions_m, np.float64)
    slots, _pred, geo_sq = store.candidates(points, obs.t_s, gate * beyond, use_index=use_index)
    if not len(slots):
        return MatchResult([None] * n, 0)
    geo = config.geo_weight_per_m2 * geo_sq / (scales[:, None] ** 2)
    fdist = _feature_distances(store, obs.features, n, slots)
    fcost = _feature_weight(store, config) * np.nan_to_num(fdist, nan=0.0)  # nothing to compare: geo decides
    cost = geo + fcost
    groups = store.class_group
    invalid = (geo_sq > config.gate_m ** 2) | (groups[class_ids][:, None] != groups[store.cls[slots]][None, :])
    if beyond > 1.0:
        limit = store.config.reid_max_latent_sq if store.feature_kind == FEATURE_LATENT else store.config.reid_max_orb
        class_gate = np.array([effective_gate_m(config, float(sc)) for sc in scales])
        unseen = np.array([obs.vehicle_id not in store.seen_by[s] for s in slots], bool)
        far = (geo > config.new_object_cost) & (geo_sq <= (beyond * class_gate[:, None]) ** 2) \
            & np.isfinite(fdist) & (np.nan_to_num(fdist, nan=np.inf) <= limit) & unseen[None, :] & ~invalid
        cost = np.where(far, config.new_object_cost, cost)
        # the wider search brings in objects the gate's own search would not: they take no part but as ``far``
        invalid |= ~(geo_sq <= gate * gate).any(axis=0)[None, :] & ~far
    cost = np.where(invalid | ~np.isfinite(cost), _UNASSIGNABLE, cost)
    assign_cost = cost
    if config.feature_decides_weight > 0 and store.feature_kind != FEATURE_NONE:
        inside = (cost <= config.new_object_cost) & np.isfinite(fdist)
        contested = inside & ((inside.sum(axis=1, keepdims=True) > 1) | (inside.sum(axis=0, keepdims=True) > 1))
        if contested.any():
            best = np.where(inside, fcost, np.inf).min(axis=1, keepdims=True)
            extra = np.where(contested, config.feature_decides_weight * (fcost - best), 0.0)
            assign_cost = cost + extra
    rows, cols = linear_sum_assignment(assign_cost)
    result: list[int | None] = [None] * n
    for r, c in zip(rows, cols):
        if cost[r, c] <= config.new_object_cost:
            result[r] = int(store.ids[slots[c]])
    return MatchResult(result, int(len(slots)), int(far[rows, cols].sum()) if beyond > 1.0 else 0)


@dataclass
class _Provenance:
    """The edge's per-object state beyond the store: combination views, history, provenance."""

    first_seen_s: float
    last_seen_s: float
    confidence: float
    cls: int = 0
    class_support: dict[int, float] = field(default_factory=dict)  # class -> summed detection confidence
    position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    vehicles: dict[str, float] = field(default_factory=dict)  # vehicle -> last time it saw the object
    vehicles_sorted: tuple[str, ...] = ()
    views: dict[str, tuple[float, tuple, float]] = field(default_factory=dict)  # vehicle -> (t, g, P)
    history: list[tuple[float, tuple]] = field(default_factory=list)
    observations: int = 0


@dataclass(frozen=True)
class _Expired:
    """What re-identification keeps of an object that expired unseen."""

    cls: int
    position_m: tuple[float, float, float]
    last_seen_s: float
    first_seen_s: float
    views: list  # its stored features (latents or ORB sets)


REID_MARGIN_M = 2.0  # how far from its last position an expired object may reappear at once
REID_YOUNG_S = 1.0  # an object first seen this recently may still turn out to be an expired one
MAX_EXPIRED = 10_000  # expired objects kept for re-identification at most (the oldest go first)


class LiveMap:
    """The edge's global map. ``apply(obs)`` matches and combines one frame and returns its delta."""

    def __init__(self, config: MapConfig | None = None, feature_kind: str = FEATURE_NONE, latent_dim: int = 0):
        self.config = config or MapConfig()
        self.store = _ObjectStore(self.config, feature_kind, latent_dim)
        self.version = 0
        self.time_s = -math.inf
        self._next_id = 1
        self._prov: dict[int, _Provenance] = {}
        self._expiry: list[tuple[float, int]] = []  # (last_seen_s, id), stale entries skipped lazily
        self._class_max_speed = self.config.class_max_speed_mps()
        self._cell_of: dict[int, tuple[int, int]] = {}  # object id -> its cell (max_objects_per_cell)
        self._cells: dict[tuple[int, int], set[int]] = {}
        self.trust: dict[str, float] = {}  # vehicle -> trust in [0, 1]; a vehicle not in it: 1
        self._expired: dict[int, _Expired] = {}  # id -> what re-identification keeps, oldest first
        self.offsets_m: dict[str, tuple[float, float]] = {}  # vehicle -> learnt localisation offset (x, y)
        self._offset_seen: dict[str, tuple[float, float, float]] = {}  # vehicle -> (t, shift) not yet confirmed
        self.counters = {"frames_applied": 0, "objects_created": 0, "objects_expired": 0, "objects_shed": 0,
                         "proposals_accepted": 0, "proposals_rematched": 0, "proposals_outside_gate": 0,
                         "velocities_clamped": 0, "views_agreeing": 0, "views_disagreeing": 0,
                         "views_disputed": 0, "objects_reidentified": 0, "matches_beyond_gate": 0,
                         "offset_updates": 0, "views_not_combined": 0}

    def __len__(self) -> int:
        return len(self._prov)

    def _expire(self, t_s: float) -> list[int]:
        removed = []
        limit = t_s - self.config.ttl_s
        while self._expiry and self._expiry[0][0] < limit:
            seen, obj_id = heapq.heappop(self._expiry)
            prov = self._prov.get(obj_id)
            if prov is not None and prov.last_seen_s == seen:
                self._keep_for_reid(obj_id, prov)
                self._remove(obj_id)
                removed.append(obj_id)
        self.counters["objects_expired"] += len(removed)
        oldest = t_s - self.config.ttl_s - self.config.reid_window_s
        while self._expired and (next(iter(self._expired.values())).last_seen_s < oldest
                                 or len(self._expired) > MAX_EXPIRED):
            del self._expired[next(iter(self._expired))]
        return sorted(removed)

    def _keep_for_reid(self, obj_id: int, prov: _Provenance) -> None:
        """A confirmed object with features that expires is kept for re-identification."""
        cfg = self.config
        if cfg.reid_window_s <= 0 or self.store.feature_kind == FEATURE_NONE \
                or prov.observations < cfg.report_min_observations:
            return
        views = self.store.views(self.store.slot_of[obj_id])
        if views:
            self._expired[obj_id] = _Expired(prov.cls, prov.position_m, prov.last_seen_s, prov.first_seen_s, views)

    def _reidentify(self, obs: FrameObservations, assigned: Sequence[int | None]) -> dict[int, int]:
        """Detection index -> expired object id, for detections that would start a new object, or that
        matched an object younger than ``REID_YOUNG_S`` (the first views of an object coming out from behind
        an occluder are partial and often look unlike it), that look like an expired object of their class
        group (feature distance under ``reid_max_*``) and lie within ``REID_MARGIN_M + reid_speed_mps x``
        its time unseen of where it was last; one-to-one, the closest looks first (Hungarian on the
        feature distance)."""
        cfg, store = self.config, self.store
        if not self._expired or obs.features is None:
            return {}
        t_s = float(obs.t_s)
        fresh = [i for i, a in enumerate(assigned)
                 if a is None or self._prov[a].first_seen_s >= t_s - REID_YOUNG_S]
        if not fresh:
            return {}
        ids = list(self._expired)
        entries = [self._expired[k] for k in ids]
        groups = store.class_group
        last_pos = np.array([e.position_m for e in entries], np.float64)
        reach = REID_MARGIN_M + cfg.reid_speed_mps * np.maximum(t_s - np.array([e.last_seen_s for e in entries]), 0.0)
        entry_group = groups[np.array([e.cls for e in entries])]
        points = np.asarray(obs.positions_m, np.float64)[fresh]
        near = (np.sum((points[:, None, :] - last_pos[None]) ** 2, axis=2) <= reach[None] ** 2) \
            & (groups[np.asarray(obs.class_ids)[fresh]][:, None] == entry_group[None])
        dist = np.full(near.shape, np.inf)
        for a, b in zip(*np.nonzero(near)):
            feature, views = obs.features[fresh[a]], entries[b].views
            if store.feature_kind == FEATURE_LATENT:
                from livemap.features import latent_sq_distances

                f = np.asarray(feature, np.float32).reshape(1, -1)
                if f.shape[1] != store.latent_dim or not np.all(np.isfinite(f)):
                    continue
                d, limit = float(latent_sq_distances(f, np.asarray(views, np.float32)[None])[0, 0]), cfg.reid_max_latent_sq
            else:
                from livemap.features import orb_distance

                if feature is None or not len(feature):
                    continue
                desc = np.asarray(feature, np.uint8).reshape(-1, 32)
                d, limit = min(orb_distance(desc, v) for v in views), cfg.reid_max_orb
            if d <= limit:
                dist[a, b] = d
        if not np.isfinite(dist).any():
            return {}
        rows, cols = linear_sum_assignment(np.where(np.isfinite(dist), dist, _UNASSIGNABLE))
        return {fresh[r]: ids[c] for r, c in zip(rows, cols) if np.isfinite(dist[r, c])}

    def _remove(self, obj_id: int) -> None:
        del self._prov[obj_id]
        self.store.remove(obj_id)
        cell = self._cell_of.pop(obj_id)
        members = self._cells[cell]
        members.discard(obj_id)
        if not members:
            del self._cells[cell]

    def _place(self, obj_id: int, position) -> None:
        """Keep the object's cell (what ``max_objects_per_cell`` counts) current."""
        size = self.config.cell_m
        cell = (math.floor(position[0] / size), math.floor(position[1] / size))
        old = self._cell_of.get(obj_id)
        if old == cell:
            return
        if old is not None:
            self._cells[old].discard(obj_id)
            if not self._cells[old]:
                del self._cells[old]
        self._cell_of[obj_id] = cell
        self._cells.setdefault(cell, set()).add(obj_id)

    def _shed(self, keep: set[int]) -> list[int]:
        """Past a bound, the oldest unconfirmed objects go first (then the oldest confirmed), a hundredth of the
        bound at a time so a full map does not pay a sort per frame; never an object of this frame (``keep``)."""
        cfg = self.config
        shed: list[int] = []

        def drop(candidates, count: int) -> None:
            order = heapq.nsmallest(count, (i for i in candidates if i not in keep),
                                    key=lambda i: (self._prov[i].observations >= cfg.report_min_observations,
                                                   self._prov[i].last_seen_s, i))
            for obj_id in order:
                self._remove(obj_id)
                shed.append(obj_id)

        for cell in [c for c, members in self._cells.items() if len(members) > cfg.max_objects_per_cell]:
            members = self._cells[cell]
            drop(list(members), len(members) - cfg.max_objects_per_cell + cfg.max_objects_per_cell // 100)
        if len(self._prov) > cfg.max_objects:
            drop(list(self._prov), len(self._prov) - cfg.max_objects + cfg.max_objects // 100)
        self.counters["objects_shed"] += len(shed)
        return shed

    def trust_of(self, vehicle_id: str) -> float:
        return self.trust.get(vehicle_id, 1.0)

    def observe_trust(self, vehicle_id: str, agreed: bool) -> None:
        """One piece of evidence about a vehicle: a view that agreed with the others' (or not), or a rejection."""
        t = self.trust.get(vehicle_id, 1.0)
        self.trust[vehicle_id] = t + self.config.trust_rate * (float(agreed) - t)

    def forget_vehicle(self, vehicle_id: str) -> None:
        self.trust.pop(vehicle_id, None)
        self.offsets_m.pop(vehicle_id, None)
        self._offset_seen.pop(vehicle_id, None)

    def match(self, obs: FrameObservations, use_index: bool = True) -> MatchResult:
        return match_frame(self.store, obs, self.config.matching, use_index)

    def apply(self, obs: FrameObservations, proposals: Sequence[int | None] | None = None,
              proposals_version: int | None = None, use_index: bool = True, clock_s: float | None = None) -> Delta:
        """Match and combine one frame. ``proposals`` (a vehicle's own matching, partition point 4) are
        used when they were made against this very map version, and re-matched otherwise. ``clock_s``: the
        edge's clock in the frames' time (None: none); the map's time and expiry never run ahead of it, so a frame
        stamped ahead of it expires nothing the edge's clock would not."""
        t_s = float(obs.t_s)
        now_s = t_s if clock_s is None else min(t_s, float(clock_s))
        self.time_s = max(self.time_s, now_s)
        removed = self._expire(now_s)
        shift = self.offsets_m.get(obs.vehicle_id)
        if shift is not None and len(obs):  # a mislocalised vehicle: its detections where the others put them
            obs = replace(obs, positions_m=(np.asarray(obs.positions_m, np.float64)
                                            + (shift[0], shift[1], 0.0)).astype(np.float32))
        # Matching ignores expired objects whether or not they have been removed yet, so proposals made at
        # this version are exactly what matching here would give.
        if proposals is not None and proposals_version == self.version \
                and len(proposals) == len(obs) and self._proposals_valid(obs, proposals):
            assigned = list(proposals)
            self.counters["proposals_accepted"] += 1
        else:
            if proposals is not None:
                self.counters["proposals_rematched"] += 1
            result = self.match(obs, use_index)
            assigned = result.object_ids
            self.counters["matches_beyond_gate"] += result.beyond_gate
        revived = self._reidentify(obs, assigned)
        for i in revived:
            if assigned[i] is not None:  # a young object that turns out to be an expired one: it goes
                self._remove(assigned[i])
                removed = sorted(removed + [assigned[i]])
                assigned[i] = None
        changed = [self._combine(obs, i, obj_id, revived.get(i)) for i, obj_id in enumerate(assigned)]
        if len(self._prov) > self.config.max_objects or len(changed) and any(
                len(self._cells[self._cell_of[s.id]]) > self.config.max_objects_per_cell for s in changed):
            removed = sorted(removed + self._shed({s.id for s in changed}))
        self.version += 1
        self.counters["frames_applied"] += 1
        return Delta(self.version, t_s, (obs.frame_id,), tuple(changed), tuple(removed))

    def _proposals_valid(self, obs: FrameObservations, proposals: Sequence[int | None]) -> bool:
        ids = [p for p in proposals if p is not None]
        if len(ids) != len(set(ids)):
            return False
        groups = self.store.class_group
        for i, p in enumerate(proposals):
            if p is not None and (p not in self._prov or groups[self.store.cls[self.store.slot_of[p]]]
                                  != groups[int(obs.class_ids[i])]):
                return False
        # Within the matching gate of the object named, as the vehicle's own matching would have had it: a
        # proposal cannot pull an object across the map.
        store, t_s = self.store, float(obs.t_s)
        for i, p in enumerate(proposals):
            if p is None:
                continue
            slot = store.slot_of[p]
            gate = effective_gate_m(self.config.matching, float(store.class_scales_m[int(obs.class_ids[i])]))
            if store.feature_kind != FEATURE_NONE and obs.vehicle_id not in store.seen_by[slot]:
                gate *= self.config.matching.beyond_gate_factor  # a look-alike beyond the gate (match_frame)
            pred = store.pos[slot] + store.vel[slot] * max(t_s - float(store.t_pos[slot]), 0.0)
            if float(np.sum((pred - np.asarray(obs.positions_m[i], np.float64)) ** 2)) > gate * gate * (1 + 1e-9):
                self.counters["proposals_outside_gate"] += 1
                return False
        return True

    def _combine(self, obs: FrameObservations, i: int, obj_id: int | None, revive: int | None = None) -> ObjectState:
        """Confidence-weighted position over the recent views of each vehicle (paper eq. 6), each view moved
        to this frame's time along the object's velocity. Plain floats: per object this is a handful of
        3-vectors, where numpy's per-call cost would dominate. ``revive``: a new object takes back this
        expired object's identity (``_reidentify``); it starts afresh otherwise (no views, no features
        but this one's), so replicas rebuild it from the delta exactly."""
        cfg = self.config
        t_s, vehicle = float(obs.t_s), obs.vehicle_id
        gx, gy, gz = (float(x) for x in obs.positions_m[i])
        conf = float(obs.confidences[i])
        cls = int(obs.class_ids[i])
        feature = obs.features[i] if obs.features is not None else None
        if obj_id is None:
            if revive is not None:
                obj_id, expired = revive, self._expired.pop(revive)
                self.counters["objects_reidentified"] += 1
            else:
                obj_id, expired = self._next_id, None
                self._next_id += 1
                self.counters["objects_created"] += 1
            slot = self.store.add(obj_id, cls, (gx, gy, gz), (0.0, 0.0, 0.0), t_s)
            prov = _Provenance(first_seen_s=t_s, last_seen_s=t_s, confidence=conf, cls=cls)
            if expired is not None:  # its identity back; confirmed anew (report_min_observations), as a
                prov.first_seen_s = expired.first_seen_s  # false detection revived must not be reported at once
            self._prov[obj_id] = prov
            prov.views[vehicle] = (t_s, (gx, gy, gz), conf)
            position = (gx, gy, gz)
        else:
            slot = self.store.slot_of[obj_id]
            prov = self._prov[obj_id]
            vx, vy, vz = prov.velocity_mps
            oldest = t_s - cfg.combine_window_s
            prov.views = {v: view for v, view in prov.views.items() if view[0] >= oldest}
            others = [(p[0] + vx * (t_s - tm), p[1] + vy * (t_s - tm), p[2] + vz * (t_s - tm))
                      for v, (tm, p, _) in prov.views.items() if v != vehicle]
            if others:  # trust: does the majority of the vehicles that see the object side with this view?
                verdict = judge((gx, gy, gz), others, cfg.trust_agree_m * float(self.store.class_scales_m[cls]))
                self.counters[VERDICT_COUNTERS[verdict]] += 1
                if verdict != DISPUTED:
                    self.observe_trust(vehicle, verdict == AGREED)
            scale = float(self.store.class_scales_m[cls])
            gate = effective_gate_m(cfg.matching, scale)
            centre = _consensus(others, cfg.consensus_m * scale)
            age = t_s - prov.last_seen_s
            px, py = prov.position_m[0] + vx * age, prov.position_m[1] + vy * age
            if others and (px - gx) ** 2 + (py - gy) ** 2 > gate * gate or centre is not None \
                    and (centre[0] - gx) ** 2 + (centre[1] - gy) ** 2 > (cfg.consensus_m * scale) ** 2:
                # Joined on its look from beyond the gate, or the others agree and not with it: the view names
                # the object but does not move it (until its vehicle's offset brings it close).
                prov.views.pop(vehicle, None)
                self.counters["views_not_combined"] += 1
            else:
                prov.views[vehicle] = (t_s, (gx, gy, gz), conf)
            if centre is not None and cfg.offset_rate > 0:
                self._learn_offset(vehicle, gx, gy, centre, gate, t_s, cfg.consensus_m * scale)
            position = self._weighted(prov.views.items(), t_s, vx, vy, vz)
        history = prov.history
        history.append((t_s, position))
        oldest = t_s - cfg.trajectory_window_s
        while len(history) > cfg.history_len or history[0][0] < oldest:
            del history[0]
        velocity, clamped = _fit_velocity(prov.history, cfg.trajectory_min_span_s,
                                          float(self._class_max_speed[prov.cls]))
        self.counters["velocities_clamped"] += clamped
        prov.position_m, prov.velocity_mps = position, velocity
        self._place(obj_id, position)
        self.store.move(slot, position, prov.velocity_mps, t_s)
        prov.last_seen_s = t_s
        prov.observations += 1
        prov.confidence = max(view[2] for view in prov.views.values())
        # Class: the one the detections' summed confidence supports most (matching kept them in one group).
        support = prov.class_support
        support[cls] = support.get(cls, 0.0) + conf
        if support[cls] > support.get(prov.cls, 0.0):
            prov.cls = cls
            self.store.cls[slot] = cls
        if vehicle in prov.views:  # its view is combined (not one that only names the object)
            if vehicle not in prov.vehicles:
                prov.vehicles_sorted = tuple(sorted((*prov.vehicles, vehicle)))
                self.store.seen_by[slot] = prov.vehicles_sorted
            prov.vehicles[vehicle] = t_s
        heapq.heappush(self._expiry, (t_s, obj_id))
        stored = self.store.add_feature(slot, feature)
        return self._state(obj_id, new_feature=stored)

    def _learn_offset(self, vehicle: str, gx: float, gy: float, centre: tuple[float, float], gate_m: float,
                      t_s: float, agree_m: float) -> None:
        """Where two or more other vehicles agree an object is (``centre``, ``_consensus``): a vehicle whose
        view lies further than the matching gate from it is off (only its look can have joined it to the
        object). The shift from the view to the centre becomes its offset when a view of another frame shows
        the same shift (within ``agree_m``; one odd view, a box cut by an occluder, must not move all that a
        vehicle sees), so its next views land inside the gate. After that every view within the gate of a
        consensus moves the offset ``offset_rate`` of the way from the view (already moved by the offset) to
        the centre, averaging over objects; one further off is taken for a wrong association and teaches
        nothing (else a wrong offset would feed on the wrong matches it makes). A vehicle's localisation
        error shifts all its views alike, so the offset converges to it (its heading error, which turns them
        about the vehicle, stays: a few tenths of a metre at 20-30 m per degree). One that has never been that
        far off learns nothing: with no fixed reference, views that roughly agree teaching each other would
        drift the whole map towards the one that is off."""
        cfg = self.config
        dx, dy = centre[0] - gx, centre[1] - gy
        far = dx * dx + dy * dy > gate_m * gate_m
        if vehicle not in self.offsets_m:
            if not far:
                return
            seen = self._offset_seen.get(vehicle)
            self._offset_seen[vehicle] = (t_s, dx, dy)
            if seen is None or seen[0] == t_s or (seen[1] - dx) ** 2 + (seen[2] - dy) ** 2 > agree_m * agree_m:
                return
            ox, oy = (seen[1] + dx) / 2.0, (seen[2] + dy) / 2.0
            del self._offset_seen[vehicle]
        elif far:
            return
        else:
            ox, oy = self.offsets_m[vehicle]
            ox, oy = ox + cfg.offset_rate * dx, oy + cfg.offset_rate * dy
        norm = math.hypot(ox, oy)
        if norm > cfg.offset_max_m:
            ox, oy = ox * cfg.offset_max_m / norm, oy * cfg.offset_max_m / norm
        self.offsets_m[vehicle] = (ox, oy)
        self.counters["offset_updates"] += 1

    def _weighted(self, views, t_s: float, vx: float, vy: float, vz: float) -> tuple[float, float, float]:
        """Eq. 6 over ``(vehicle, (t, g, P))`` views, each moved to ``t_s`` and weighted P x the vehicle's trust."""
        floor = self.config.trust_min
        sw = sx = sy = sz = 0.0
        for v, (tm, (px, py, pz), pm) in views:
            dt = t_s - tm
            w = pm * max(self.trust.get(v, 1.0), floor)
            sw += w
            sx += w * (px + vx * dt)
            sy += w * (py + vy * dt)
            sz += w * (pz + vz * dt)
        sw = max(sw, 1e-9)
        return (sx / sw, sy / sw, sz / sw)

    def _state(self, obj_id: int, new_feature: np.ndarray | None = None) -> ObjectState:
        prov = self._prov[obj_id]
        return ObjectState(obj_id, prov.cls, prov.position_m, prov.velocity_mps, prov.confidence, prov.first_seen_s,
                           prov.last_seen_s, prov.vehicles_sorted, prov.observations, new_feature)

    def snapshot(self) -> Snapshot:
        ids = sorted(self._prov)
        features = {i: self.store.views(self.store.slot_of[i]) for i in ids} \
            if self.store.feature_kind != FEATURE_NONE else {}
        return Snapshot(self.version, self.time_s, tuple(self._state(i) for i in ids), features)

    def objects(self) -> list[ObjectState]:
        return [self._state(i) for i in sorted(self._prov)]


def _consensus(views: list, agree_m: float) -> tuple[float, float] | None:
    """The mean (x, y) of two or more views (other vehicles', moved to one time) each two of which lie within
    ``agree_m`` of each other; None otherwise (fewer, or they disagree: nobody can tell who is right)."""
    if len(views) < 2:
        return None
    r2 = agree_m * agree_m
    if any((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 > r2 for a, b in itertools.combinations(views, 2)):
        return None
    return (sum(p[0] for p in views) / len(views), sum(p[1] for p in views) / len(views))


_CLASS_WIDTH_M = np.array([CLASS_FOOTPRINT_M[name][1] for name in CLASS_NAMES])


def unique_by_footprint(positions_m: np.ndarray, class_ids: np.ndarray, priority: np.ndarray,
                        width_fraction: float, group_of_class: Sequence[int] | None = None) -> np.ndarray:
    """Mask of the items (one frame's detections, or map objects) that are not duplicates: greedily by
    ``priority`` (highest first; ties in input order), an item is dropped when a kept one of its class group
    (``group_of_class``: ``livemap.classes.class_group_ids``; None: each class alone) lies closer than
    ``width_fraction`` times the wider of the two classes' footprint widths: two such objects would
    overlap. Candidate pairs come from a k-d tree, so a whole map costs about what its close pairs do."""
    n = len(positions_m)
    if n < 2 or width_fraction <= 0.0:
        return np.ones(n, bool)
    class_ids = np.asarray(class_ids, np.int64)
    group = class_ids if group_of_class is None else np.asarray(group_of_class, np.int64)[class_ids]
    width = _CLASS_WIDTH_M[class_ids]
    pos = np.asarray(positions_m, np.float64)
    pairs = cKDTree(pos).query_pairs(width_fraction * float(width.max()), output_type="ndarray")
    if not len(pairs):
        return np.ones(n, bool)
    i, j = pairs[:, 0], pairs[:, 1]
    close = (group[i] == group[j]) & (np.linalg.norm(pos[i] - pos[j], axis=1)
                                      < width_fraction * np.maximum(width[i], width[j]))
    neighbours: dict[int, list[int]] = {}
    for a, b in pairs[close].tolist():
        neighbours.setdefault(a, []).append(b)
        neighbours.setdefault(b, []).append(a)
    keep = np.zeros(n, bool)  # an item not yet reached is not kept, so only higher priorities count
    for k in np.argsort(-np.asarray(priority, np.float64), kind="stable").tolist():
        keep[k] = not any(keep[m] for m in neighbours.get(k, ()))
    return keep


def reported_view(states: Iterable[ObjectState], t_s: float, config: MapConfig) -> list[ObjectState]:
    """The map a consumer should act on at ``t_s``: confirmed objects (at least
    ``report_min_observations`` detections combined) seen within ``report_coast_s``, moved to ``t_s`` along
    their velocity. The map itself keeps every object for its TTL, to re-associate what it sees again; a
    false detection seldom repeats, and an object the cameras stopped seeing is mostly gone. Two of these
    objects of one class group (``matching.class_groups``) closer than ``report_duplicate_width_fraction``
    of the wider class footprint's width would overlap: they are one object the map holds twice (views
    that matching did not join, often from two vehicles), and only the one with more detections combined is
    reported."""
    out = []
    for s in states:
        age_s = t_s - s.last_seen_s
        if s.observations < config.report_min_observations or age_s > config.report_coast_s + 1e-6:
            continue
        if age_s > 0.0:
            s = replace(s, position_m=tuple(p + v * age_s for p, v in zip(s.position_m, s.velocity_mps)))
        out.append(s)
    if len(out) > 1 and config.report_duplicate_width_fraction > 0.0:
        keep = unique_by_footprint(np.array([s.position_m for s in out]), np.array([s.cls for s in out]),
                                   np.array([s.observations for s in out]), config.report_duplicate_width_fraction,
                                   config.matching.group_ids())
        out = [s for s, k in zip(out, keep) if k]
    return out


def _fit_velocity(history: list[tuple[float, tuple[float, float, float]]], min_span_s: float,
                  max_speed_mps: float = MAX_SPEED_MPS) -> tuple[tuple[float, float, float], bool]:
    """Least-squares constant velocity over the history (the matcher's trajectory model), clamped. Zero
    until the history spans ``min_span_s``: two views a few milliseconds apart turn position noise into
    absurd speeds. Returns the velocity and whether it was clamped (to ``max_speed_mps``, the object's class's)."""
    n = len(history)
    if n < 2 or history[-1][0] - history[0][0] < min_span_s:
        return (0.0, 0.0, 0.0), False
    st = sx = sy = sz = 0.0
    for t, (x, y, z) in history:
        st += t
        sx += x
        sy += y
        sz += z
    t_mean, x_mean, y_mean, z_mean = st / n, sx / n, sy / n, sz / n
    denom = vx = vy = vz = 0.0
    for t, (x, y, z) in history:
        dt = t - t_mean
        denom += dt * dt
        vx += dt * (x - x_mean)
        vy += dt * (y - y_mean)
        vz += dt * (z - z_mean)
    if denom < 1e-6:
        return (0.0, 0.0, 0.0), False
    vx, vy, vz = vx / denom, vy / denom, vz / denom
    speed = math.sqrt(vx * vx + vy * vy + vz * vz)
    limit = min(max_speed_mps, MAX_SPEED_MPS)
    if speed > limit:
        scale = limit / speed
        return (vx * scale, vy * scale, vz * scale), True
    return (vx, vy, vz), False


class LocalMapReplica:
    """A vehicle's copy of the map, built from snapshots and deltas applied in order.

    ``apply(delta)`` returns False (and changes nothing) on a gap: the caller asks for a snapshot.
    ``match(obs)`` gives the edge's matching at the replica's version (partition point 4).
    """

    def __init__(self, config: MapConfig | None = None, feature_kind: str = FEATURE_NONE, latent_dim: int = 0):
        self.config = config or MapConfig()
        self.feature_kind, self.latent_dim = feature_kind, latent_dim
        self.store = _ObjectStore(self.config, feature_kind, latent_dim)
        self.version = 0
        self.states: dict[int, ObjectState] = {}
        self.gaps = 0

    def load_snapshot(self, snapshot: Snapshot) -> None:
        self.store = _ObjectStore(self.config, self.feature_kind, self.latent_dim)
        self.states = {}
        for state in snapshot.objects:
            self._upsert(state)
            for f in snapshot.features.get(state.id, ()):
                self.store.add_feature(self.store.slot_of[state.id], f)
        self.version = snapshot.version

    def apply(self, delta: Delta) -> bool:
        if delta.version <= self.version:
            return True  # already applied (a duplicate or a delta older than the snapshot)
        if delta.version != self.version + 1:
            self.gaps += 1
            return False
        for obj_id in delta.removed:
            if obj_id in self.states:
                del self.states[obj_id]
                self.store.remove(obj_id)
        for state in delta.changed:
            self._upsert(state)
            if state.new_feature is not None:
                self.store.add_feature(self.store.slot_of[state.id], state.new_feature)
        self.version = delta.version
        return True

    def _upsert(self, state: ObjectState) -> None:
        slot = self.store.slot_of.get(state.id)
        if slot is None:
            self.store.add(state.id, state.cls, state.position_m, state.velocity_mps, state.last_seen_s)
        else:
            self.store.move(slot, state.position_m, state.velocity_mps, state.last_seen_s)
            self.store.cls[slot] = state.cls  # the edge's class vote (within the object's class group)
        self.store.seen_by[self.store.slot_of[state.id]] = state.vehicles
        self.states[state.id] = state

    def match(self, obs: FrameObservations) -> MatchResult:
        return match_frame(self.store, obs, self.config.matching)
