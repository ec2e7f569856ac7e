"""Point cloud forecasting metrics: CD, NFCD, L1 and AbsRel, per horizon and averaged.

Two protocols, both scoring one *frame* (one future sweep of one sample) at a time, then averaging the
per-frame numbers per horizon and over all frames (the 4D-Occ and Argoverse 2 kits average frames, not rays):

=========================  ===================================  ==========================================
                           ``evalkit``                          ``4d-occ``
=========================  ===================================  ==========================================
what is predicted          a depth per given query ray          a depth per GT ray (same index, from that
                                                                ray's origin), or a free point cloud
                                                                (matched to GT rays by direction)
CD (m^2)                   between o_i + d_i u_i and            the same (a free cloud: as given)
                           o_i + d^_i u_i
NFCD (m^2)                 CD of the points of each cloud inside the near field ``NEAR_FIELD``
L1 (m), AbsRel (fraction)  on the raw depths                    on depths clamped along each GT ray to
                                                                the near-field box, as 4D-Occ's metric
                                                                code does (below)
used by                    the AV2 4D occupancy challenge       4D-Occ's test protocol (the paper's
                           (``av2_challenge.score_submission``)  Table 1 on AV2 LiDAR, nuScenes, KITTI)
=========================  ===================================  ==========================================

CD = mean over GT of the squared distance to the nearest prediction / 2 + mean over predictions of the
squared distance to the nearest GT point / 2 (the paper's appendix). Following the challenge kit, NFCD of a
frame with no point in the near field on either side is 0. With one-to-one rays from a shared origin
inside the near field, the two modes give the same numbers (a test checks it).

``4d-occ`` follows 4D-Occ's metric code (``utils/evaluation.py`` of its repository) rule by rule: returns
within 1 cm of the sensor are dropped; a return outside the near field moves back along its ray to where
the ray leaves the box, tested with a 2 cm tolerance; a ray from an origin outside the box enters it along
the ray; L1 and AbsRel sum over the scored rays and divide by the rays kept. Predictions made on the GT
rays are paired with their ray (``frame_metrics_4docc``); only a free predicted cloud is matched to rays by
direction, with the reference's angles (``frame_metrics_4docc_points``).

Nearest neighbours: scipy's ``cKDTree`` for CPU tensors, a tiled ``torch.cdist`` + running min for CUDA
tensors (memory bounded by ``TILE_ELEMENTS`` whatever the cloud sizes).
"""

from dataclasses import dataclass, field
from typing import Dict, Optional, Sequence

import numpy as np
import torch
from scipy.spatial import cKDTree

NEAR_FIELD = (-70.0, -70.0, -4.5, 70.0, 70.0, 4.5)
"""Near-field box (x_min, y_min, z_min, x_max, y_max, z_max) in metres, ego frame."""

MODES = ("evalkit", "4d-occ")
METRICS = ("NFCD", "CD", "AbsRel", "L1")
TILE_ELEMENTS = 1 << 24
"""Most distances one tile of the GPU nearest-neighbour search holds (64 MiB in float32)."""


def _check_points(name: str, p: torch.Tensor) -> None:
    if not isinstance(p, torch.Tensor):
        raise TypeError(f"argument '{name}' must be a torch.Tensor, got {type(p).__name__}")
    if p.dim() != 2 or p.shape[1] != 3:
        raise ValueError(f"argument '{name}' must have shape [N, 3], got {tuple(p.shape)}")
    if p.shape[0] == 0:
        raise ValueError(f"argument '{name}' must hold at least one point, got shape {tuple(p.shape)}")
    if not p.is_floating_point():
        raise ValueError(f"argument '{name}' must be floating point, got {p.dtype}")
    if not torch.isfinite(p).all():
        raise ValueError(f"argument '{name}' must be finite, got non-finite values")


def _nearest_tiled(query: torch.Tensor, ref: torch.Tensor, tile_elements: int):
    """Tiled exact search: running min over ref tiles of ``cdist`` (no matmul trick, so no cancellation)."""
    n, m = query.shape[0], ref.shape[0]
    ref_tile = max(1, min(m, tile_elements))
    query_tile = max(1, tile_elements // ref_tile)
    best_sq = torch.empty(n, dtype=query.dtype, device=query.device)
    best_idx = torch.empty(n, dtype=torch.int64, device=query.device)
    for q0 in range(0, n, query_tile):
        q = query[q0:q0 + query_tile]
        run_sq = torch.full((q.shape[0],), float("inf"), dtype=query.dtype, device=query.device)
        run_idx = torch.zeros(q.shape[0], dtype=torch.int64, device=query.device)
        for r0 in range(0, m, ref_tile):
            d = torch.cdist(q, ref[r0:r0 + ref_tile], compute_mode="donot_use_mm_for_euclid_dist")
            tile_sq, tile_idx = d.square().min(dim=1)
            better = tile_sq < run_sq
            run_sq = torch.where(better, tile_sq, run_sq)
            run_idx = torch.where(better, tile_idx + r0, run_idx)
        best_sq[q0:q0 + q.shape[0]] = run_sq
        best_idx[q0:q0 + q.shape[0]] = run_idx
    return best_sq, best_idx


def nearest_neighbors(query: torch.Tensor, ref: torch.Tensor, backend: Optional[str] = None,
                      tile_elements: int = TILE_ELEMENTS):
    """For each query point, the squared distance to and index of its nearest reference point.

    Args:
        query: [N, D] points; ref: [M, D] points (same device), D >= 1, M >= 1.
        backend: ``"kdtree"`` (scipy's cKDTree on the CPU, all cores; the default for any device: a
            sweep's clouds are at most ~1e5 points, O(N log M) beats the O(N M) tiles even on a GPU, where
            the tiles cost 0.24 s per CD of ~1e4 points, bench/RESULTS.md) or ``"tiled"`` (torch, exact
            brute force on the tensors' device).
    Returns:
        (squared distance [N] in the query's dtype and device, index [N] int64 into ``ref``).
    """
    if query.device != ref.device:
        raise ValueError(f"argument 'ref' must be on the device of 'query' ({query.device}), got {ref.device}")
    backend = backend or "kdtree"
    if backend == "tiled":
        return _nearest_tiled(query, ref.to(query.dtype), tile_elements)
    if backend != "kdtree":
        raise ValueError(f"argument 'backend' must be 'kdtree', 'tiled' or None, got {backend!r}")
    q = query.detach().cpu().double().numpy()
    dist, idx = cKDTree(ref.detach().cpu().double().numpy()).query(q, k=1, workers=-1)
    return (torch.from_numpy(np.square(dist)).to(query.dtype).to(query.device),
            torch.from_numpy(idx.astype(np.int64)).to(query.device))


def chamfer_distance(gt: torch.Tensor, pred: torch.Tensor, backend: Optional[str] = None) -> float:
    """CD in m^2: half the mean nearest squared distance GT -> prediction plus half prediction -> GT.

    Args: gt [N, 3], pred [M, 3] points in metres, N, M >= 1.
    """
    _check_points("gt", gt)
    _check_points("pred", pred)
    to_pred, _ = nearest_neighbors(gt, pred, backend)
    to_gt, _ = nearest_neighbors(pred, gt, backend)
    return 0.5 * float(to_pred.double().mean()) + 0.5 * float(to_gt.double().mean())


def in_box(points: torch.Tensor, box: Sequence[float] = NEAR_FIELD) -> torch.Tensor:
    """bool [N]: points [N, 3] inside the closed box (x_min, y_min, z_min, x_max, y_max, z_max)."""
    lo = points.new_tensor(box[:3])
    hi = points.new_tensor(box[3:])
    return ((points >= lo) & (points <= hi)).all(dim=1)


def near_field_chamfer_distance(gt: torch.Tensor, pred: torch.Tensor, box: Sequence[float] = NEAR_FIELD,
                                backend: Optional[str] = None) -> float:
    """NFCD in m^2: CD of the points of each cloud inside ``box``; 0 when either side has none there."""
    _check_points("gt", gt)
    _check_points("pred", pred)
    gt_in, pred_in = gt[in_box(gt, box)], pred[in_box(pred, box)]
    if gt_in.shape[0] == 0 or pred_in.shape[0] == 0:
        return 0.0
    return chamfer_distance(gt_in, pred_in, backend)


def depth_errors(gt_depth: torch.Tensor, pred_depth: torch.Tensor):
    """(L1 in m, AbsRel as a fraction) of per-ray depths [N] (GT depths must be positive)."""
    if gt_depth.shape != pred_depth.shape:
        raise ValueError(f"argument 'pred_depth' must have the shape of 'gt_depth' {tuple(gt_depth.shape)}, "
                         f"got {tuple(pred_depth.shape)}")
    if gt_depth.numel() == 0:
        raise ValueError("argument 'gt_depth' must hold at least one ray, got none")
    if not (gt_depth > 0).all():
        raise ValueError("argument 'gt_depth' must be positive (AbsRel divides by it)")
    err = (gt_depth.double() - pred_depth.double()).abs()
    return float(err.mean()), float((err / gt_depth.double()).mean())


def _unit(v: torch.Tensor, name: str) -> torch.Tensor:
    norm = v.norm(dim=1, keepdim=True)
    if not (norm > 0).all():
        raise ValueError(f"argument '{name}' has rays of zero length")
    return v / norm


def ray_cloud_distances(origins: torch.Tensor, unit: torch.Tensor, gt_depth: torch.Tensor,
                        pred_depth: torch.Tensor, box: Sequence[float] = NEAR_FIELD,
                        backend: Optional[str] = None) -> Dict[str, float]:
    """{"NFCD", "CD"} (m^2) between the points o_i + d_i u_i and o_i + d^_i u_i of the rays with a return
    (gt_depth > 0); unit directions. Both protocols score a frame's clouds this way, so a caller scoring one
    prediction in both computes it once (the ``distances`` argument of the frame metrics)."""
    present = gt_depth > 0
    gt_points = (origins + unit * gt_depth[:, None])[present]
    pred_points = (origins + unit * pred_depth[:, None])[present]
    return {"NFCD": near_field_chamfer_distance(gt_points, pred_points, box, backend),
            "CD": chamfer_distance(gt_points, pred_points, backend)}


def frame_metrics_evalkit(origins: torch.Tensor, directions: torch.Tensor, gt_depth: torch.Tensor,
                          pred_depth: torch.Tensor, box: Sequence[float] = NEAR_FIELD,
                          backend: Optional[str] = None,
                          distances: Optional[Dict[str, float]] = None) -> Dict[str, float]:
    """``evalkit`` metrics of one frame: a predicted depth per given query ray.

    Args:
        origins [N, 3] sensor origins (m), directions [N, 3] ray directions (normalised here),
        gt_depth [N] and pred_depth [N] depths along them (m); ``distances`` this frame's
        ``ray_cloud_distances`` when already computed.
    Returns: {"NFCD", "CD" (m^2), "AbsRel" (fraction), "L1" (m)}.
    """
    _check_points("origins", origins)
    _check_points("directions", directions)
    if not torch.isfinite(pred_depth).all():
        raise ValueError("argument 'pred_depth' must be finite, got non-finite values")
    l1, absrel = depth_errors(gt_depth, pred_depth)
    if distances is None:
        distances = ray_cloud_distances(origins, _unit(directions, "directions"), gt_depth, pred_depth, box, backend)
    return {**distances, "AbsRel": absrel, "L1": l1}


CLAMP_TOLERANCE = 0.02
"""Metres by which the 4D-Occ metric widens the near field when it tests whether a point is inside it."""
NEAR_SENSOR = 0.01
"""The 4D-Occ metric drops rays whose return (or clamped return) lies within this many metres of the sensor."""
_PARALLEL = 1e-8  # |u_k| at or below this: the 4D-Occ metric treats the ray as parallel to that pair of planes
_FAR = 1e8  # ... and puts those planes this far along the ray
_PLANE_SLACK = 1e-4  # a plane this far behind the point it is searched from still counts


def _inside(points: torch.Tensor, box: Sequence[float], tolerance: float = 0.0) -> torch.Tensor:
    lo = points.new_tensor(box[:3]) - tolerance
    hi = points.new_tensor(box[3:]) + tolerance
    return ((points >= lo) & (points <= hi)).all(dim=-1)


def _first_plane(start: torch.Tensor, step: torch.Tensor, box: Sequence[float]) -> torch.Tensor:
    """Per row, the smallest s >= -1e-4 at which start + s * step lies on one of the box's six planes and
    inside the box widened by ``CLAMP_TOLERANCE``; inf when there is none. start, step [N, 3] -> [N]."""
    planes = torch.cat([start.new_tensor(box[:3]), start.new_tensor(box[3:])])          # [6]
    axis = torch.tensor([0, 1, 2, 0, 1, 2], device=start.device)
    s = (planes - start[:, axis]) / step[:, axis]                                       # [N, 6]
    s = torch.where(step[:, axis].abs() <= _PARALLEL, torch.full_like(s, _FAR), s)
    hit = start[:, None, :] + s[..., None] * step[:, None, :]                           # [N, 6, 3]
    ok = (s + _PLANE_SLACK >= 0) & _inside(hit, box, CLAMP_TOLERANCE)
    return torch.where(ok, s, torch.full_like(s, float("inf"))).min(dim=1).values


def clamp_rays(origins: torch.Tensor, directions: torch.Tensor, depth: torch.Tensor,
               box: Sequence[float] = NEAR_FIELD):
    """The 4D-Occ metric's clamp of returns to the near field, along each ray, as distances from its origin.

    Args: origins [N, 3] (m), unit directions [N, 3], depth [N] >= 0 (m), float64 advised.
    Returns (start [N], end [N], hits [N] bool), all along the ray from its origin (m):
    - a return inside ``box`` (closed, exact) stays: start 0, end = depth (even from an origin outside it);
    - else, from an origin outside the box widened by ``CLAMP_TOLERANCE``, the ray enters the box at
      ``start`` (the nearest box plane met inside the widened box); ``hits`` is False when there is none;
      a return before that entry moves to it (end = start);
    - a return still outside the widened box moves back along the ray to the nearest box plane met inside
      the widened box (where the ray leaves the box); one within the tolerance stays where it is.
    """
    o, u, d = origins.double(), directions.double(), depth.double()
    point = o + u * d[:, None]
    inner = _inside(point, box)
    outside_origin = ~_inside(o, box, CLAMP_TOLERANCE)
    entry = torch.zeros_like(d)
    if outside_origin.any():  # only those rays search for their entry (sensors inside the box need none)
        entry[outside_origin] = _first_plane(o[outside_origin], u[outside_origin], box)
    hits = inner | torch.isfinite(entry)
    start = torch.where(inner, torch.zeros_like(d), entry)
    end = torch.where(inner, d, torch.maximum(d, torch.where(hits, entry, d)))
    moved_back = ~inner & hits & ~_inside(o + u * end[:, None], box, CLAMP_TOLERANCE)
    if moved_back.any():
        back = _first_plane(o[moved_back] + u[moved_back] * end[moved_back, None], -u[moved_back], box)
        end = end.clone()
        end[moved_back] = end[moved_back] - back
    return start, end, hits


def ray_errors_4docc(origins: torch.Tensor, directions: torch.Tensor, gt_depth: torch.Tensor,
                     pred_depth: torch.Tensor, box: Sequence[float] = NEAR_FIELD) -> Optional[Dict[str, float]]:
    """L1 (m) and AbsRel (fraction) of predictions made on the GT rays, as 4D-Occ's metric computes them.

    Ray i's prediction ``pred_depth[i]`` lies on GT ray i (origin ``origins[i]``, unit ``directions[i]``).
    Rays whose return is within ``NEAR_SENSOR`` of its origin are dropped; both returns are clamped
    (``clamp_rays``); the error of a ray is |clamped GT end - clamped prediction end| and its AbsRel divides
    by the clamped GT length (end - start). Rays that miss the box or whose clamped GT length is within
    ``NEAR_SENSOR`` add no error but stay in the count, as in the reference: L1 = sum / rays kept.
    Returns {"L1", "AbsRel", "rays"} or None when no ray is kept.
    """
    if not (gt_depth.shape == pred_depth.shape == origins.shape[:1] == directions.shape[:1]):
        raise ValueError(f"arguments 'origins' {tuple(origins.shape)}, 'directions' {tuple(directions.shape)}, "
                         f"'gt_depth' {tuple(gt_depth.shape)} and 'pred_depth' {tuple(pred_depth.shape)} "
                         f"must describe the same rays")
    bad = ~(torch.isfinite(pred_depth) & (pred_depth >= 0))
    if bad.any():
        raise ValueError(f"argument 'pred_depth' must be >= 0 and finite, got {int(bad.sum())} of "
                         f"{pred_depth.numel()} that are not (e.g. {pred_depth[bad][0].item()})")
    keep = gt_depth.double() > NEAR_SENSOR
    count = int(keep.sum())
    if count == 0:
        return None
    o, u = origins[keep].double(), directions[keep].double()
    gt_start, gt_end, hits = clamp_rays(o, u, gt_depth[keep], box)
    _, pred_end, _ = clamp_rays(o, u, pred_depth[keep].to(o.dtype), box)
    length = gt_end - gt_start
    scored = hits & (length > NEAR_SENSOR)
    err = (gt_end - pred_end).abs()[scored]
    return {"L1": float(err.sum()) / count, "AbsRel": float((err / length[scored]).sum()) / count,
            "rays": count}


def frame_metrics_4docc(origins: torch.Tensor, directions: torch.Tensor, gt_depth: torch.Tensor,
                        pred_depth: torch.Tensor, box: Sequence[float] = NEAR_FIELD,
                        backend: Optional[str] = None,
                        distances: Optional[Dict[str, float]] = None) -> Optional[Dict[str, float]]:
    """``4d-occ`` metrics of one frame whose predictions were made on its GT rays (same index).

    Args: origins [N, 3] each ray's own origin (m), directions [N, 3] (normalised here), gt_depth [N] and
    pred_depth [N] (m) along them. CD and NFCD between the points o_i + d_i u_i and o_i + d^_i u_i (rays
    with a return at their origin left out: ``ray_cloud_distances``, or ``distances`` when given); L1 and
    AbsRel by ``ray_errors_4docc``.
    Returns {"NFCD", "CD" (m^2), "AbsRel" (fraction), "L1" (m), "rays"} or None when no ray is scored.
    """
    _check_points("origins", origins)
    _check_points("directions", directions)
    if not torch.isfinite(pred_depth).all():
        raise ValueError("argument 'pred_depth' must be finite, got non-finite values")
    unit = _unit(directions, "directions")
    errors = ray_errors_4docc(origins, unit, gt_depth, pred_depth, box)
    if errors is None:
        return None
    if distances is None:
        distances = ray_cloud_distances(origins, unit, gt_depth, pred_depth, box, backend)
    return {**distances, **errors}


def spherical_angles(vectors: torch.Tensor) -> torch.Tensor:
    """[N, 2] the angles by which 4D-Occ's metric matches free point clouds to rays: (atan2(x, y),
    atan2(z, y)) of vectors [N, 3] from the sensor (its own convention, kept as is)."""
    return torch.stack([torch.atan2(vectors[:, 0], vectors[:, 1]), torch.atan2(vectors[:, 2], vectors[:, 1])], 1)


def frame_metrics_4docc_points(origin: torch.Tensor, gt_points: torch.Tensor, pred_points: torch.Tensor,
                               box: Sequence[float] = NEAR_FIELD,
                               backend: Optional[str] = None) -> Optional[Dict[str, float]]:
    """``4d-occ`` metrics of a free predicted point cloud (no ray correspondence) against one sweep.

    As the reference: from the sweep origin [3], points within ``NEAR_SENSOR`` of it are dropped on both
    sides; each GT point takes the range of the predicted point nearest in ``spherical_angles``; that range
    along the GT ray is scored by ``ray_errors_4docc``. CD and NFCD between the clouds as given.
    Returns {"NFCD", "CD", "AbsRel", "L1", "rays"} or None when no GT point is farther than ``NEAR_SENSOR``.
    """
    _check_points("gt_points", gt_points)
    _check_points("pred_points", pred_points)
    if origin.shape != (3,) or not torch.isfinite(origin).all():
        raise ValueError(f"argument 'origin' must be a finite [3] tensor, got shape {tuple(origin.shape)}")
    origin = origin.to(gt_points).double()
    gt_vec, pred_vec = gt_points.double() - origin, pred_points.to(gt_points).double() - origin
    gt_range, pred_range = gt_vec.norm(dim=1), pred_vec.norm(dim=1)
    keep, keep_pred = gt_range > NEAR_SENSOR, pred_range > NEAR_SENSOR
    if not keep.any() or not keep_pred.any():
        return None
    _, match = nearest_neighbors(spherical_angles(gt_vec[keep]), spherical_angles(pred_vec[keep_pred]), backend)
    gt_range = gt_range[keep]
    unit = gt_vec[keep] / gt_range[:, None]
    errors = ray_errors_4docc(origin.expand_as(unit), unit, gt_range, pred_range[keep_pred][match], box)
    return {"NFCD": near_field_chamfer_distance(gt_points, pred_points, box, backend),
            "CD": chamfer_distance(gt_points, pred_points, backend), **errors}


@dataclass
class MetricAccumulator:
    """Streams per-frame metrics and reports them per horizon and averaged over all frames.

    ``add`` every frame, with None for a frame that had no scored ray (counted as ``empty``, never
    averaged, never dropped silently); ``metrics`` the keys averaged; ``summary`` gives
    {"per_horizon": {horizon: {metric: mean, "frames": n, "empty": m}}, "average": {metric: mean,
    "frames": n, "empty": m}} (a mean is None where no frame was scored).
    """

    metrics: Sequence[str] = METRICS
    sums: Dict[str, Dict[str, float]] = field(default_factory=dict)
    counts: Dict[str, int] = field(default_factory=dict)
    empty: Dict[str, int] = field(default_factory=dict)

    def add(self, horizon: str, metrics: Optional[Dict[str, float]]) -> None:
        """Adds one frame's metrics at ``horizon``; None counts the frame as empty."""
        bucket = self.sums.setdefault(horizon, {k: 0.0 for k in self.metrics})
        self.counts.setdefault(horizon, 0)
        if metrics is None:
            self.empty[horizon] = self.empty.get(horizon, 0) + 1
            return
        for k in self.metrics:
            bucket[k] += metrics[k]
        self.counts[horizon] += 1

    def summary(self) -> Dict[str, Dict]:
        """Per-horizon and overall means with frame counts (class docstring); ValueError if nothing was added."""
        if not self.sums:
            raise ValueError("no frame was scored")

        def means(sums, n):
            return {k: (sums[k] / n if n else None) for k in self.metrics}

        per_horizon = {h: {**means(s, self.counts[h]), "frames": self.counts[h], "empty": self.empty.get(h, 0)}
                       for h, s in self.sums.items()}
        total = sum(self.counts.values())
        totals = {k: sum(s[k] for s in self.sums.values()) for k in self.metrics}
        return {"per_horizon": per_horizon,
                "average": {**means(totals, total), "frames": total, "empty": sum(self.empty.values())}}
