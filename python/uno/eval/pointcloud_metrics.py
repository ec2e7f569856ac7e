"""Point cloud forecasting metrics: CD, NFCD, L1 and AbsRel, per horizon and averaged.

Two protocols, both scoring one *frame* (one future sweep of one sample) at a time, then averaging the
per-frame numbers per horizon and over all frames (the 4D-Occ and Argoverse 2 kits average frames, not rays):

=========================  ===================================  ==========================================
                           ``evalkit``                          ``4d-occ``
=========================  ===================================  ==========================================
what is predicted          a depth per given query ray          any point cloud (no ray correspondence)
ray correspondence         by index: prediction i is ray i      GT ray i takes the depth of the predicted
                                                                point whose direction from the sweep
                                                                origin is nearest on the unit sphere
CD (m^2)                   between o_i + d_i u_i and            between the GT and the predicted points
                           o_i + d^_i u_i                       as given
NFCD (m^2)                 CD of the points of each cloud inside the near field ``NEAR_FIELD``
L1 (m), AbsRel (fraction)  on the raw depths                    on depths clamped along each GT ray to
                                                                the near-field box (both GT and matched
                                                                prediction), as 4D-Occ's test code does
used by                    the AV2 4D occupancy challenge       4D-Occ's test protocol (the paper's
                           (``av2_challenge.score_submission``)  Table 1 on AV2 LiDAR, nuScenes, KITTI)
=========================  ===================================  ==========================================

CD = mean over GT of the squared distance to the nearest prediction / 2 + mean over predictions of the
squared distance to the nearest GT point / 2 (the paper's appendix). Following the challenge kit, NFCD of a
frame with no point in the near field on either side is 0. With one-to-one rays from a shared origin
inside the near field, the two modes give the same numbers (a test checks it).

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
        backend: ``"kdtree"`` (scipy, CPU), ``"tiled"`` (torch, any device) or None: kdtree for CPU
            tensors, tiled otherwise.
    Returns:
        (squared distance [N] in the query's dtype and device, index [N] int64 into ``ref``).
    """
    if query.device != ref.device:
        raise ValueError(f"argument 'ref' must be on the device of 'query' ({query.device}), got {ref.device}")
    if backend is None:
        backend = "kdtree" if query.device.type == "cpu" else "tiled"
    if backend == "tiled":
        return _nearest_tiled(query, ref.to(query.dtype), tile_elements)
    if backend != "kdtree":
        raise ValueError(f"argument 'backend' must be 'kdtree', 'tiled' or None, got {backend!r}")
    q = query.detach().cpu().double().numpy()
    dist, idx = cKDTree(ref.detach().cpu().double().numpy()).query(q, k=1)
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


def box_exit_distance(origins: torch.Tensor, directions: torch.Tensor,
                      box: Sequence[float] = NEAR_FIELD) -> torch.Tensor:
    """Distance [N] (m) along each unit direction [N, 3] from its origin [N, 3] to where it leaves ``box``.

    Slab method; origins are expected inside the box (0 is returned for an origin outside it).
    """
    lo = origins.new_tensor(box[:3])
    hi = origins.new_tensor(box[3:])
    # A zero direction component never reaches that pair of planes: infinite exit distance.
    never = torch.full_like(origins, float("inf"))
    t_hi = torch.where(directions > 0, (hi - origins) / directions, never)
    t_lo = torch.where(directions < 0, (lo - origins) / directions, never)
    return torch.minimum(t_hi, t_lo).min(dim=1).values.clamp_min(0.0)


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


def frame_metrics_evalkit(origins: torch.Tensor, directions: torch.Tensor, gt_depth: torch.Tensor,
                          pred_depth: torch.Tensor, box: Sequence[float] = NEAR_FIELD,
                          backend: Optional[str] = None) -> Dict[str, float]:
    """``evalkit`` metrics of one frame: a predicted depth per given query ray.

    Args:
        origins [N, 3] sensor origins (m), directions [N, 3] ray directions (normalised here),
        gt_depth [N] and pred_depth [N] depths along them (m).
    Returns: {"NFCD", "CD" (m^2), "AbsRel" (fraction), "L1" (m)}.
    """
    _check_points("origins", origins)
    _check_points("directions", directions)
    if not torch.isfinite(pred_depth).all():
        raise ValueError("argument 'pred_depth' must be finite, got non-finite values")
    l1, absrel = depth_errors(gt_depth, pred_depth)
    unit = _unit(directions, "directions")
    gt_points = origins + unit * gt_depth[:, None]
    pred_points = origins + unit * pred_depth[:, None]
    return {"NFCD": near_field_chamfer_distance(gt_points, pred_points, box, backend),
            "CD": chamfer_distance(gt_points, pred_points, backend), "AbsRel": absrel, "L1": l1}


def frame_metrics_4docc(origin: torch.Tensor, gt_points: torch.Tensor, pred_points: torch.Tensor,
                        box: Sequence[float] = NEAR_FIELD, backend: Optional[str] = None) -> Dict[str, float]:
    """``4d-occ`` metrics of one frame: any predicted cloud against the GT cloud of one sweep.

    Args:
        origin [3] the sweep's sensor origin (m), gt_points [N, 3] and pred_points [M, 3] (m).
    Returns: {"NFCD", "CD" (m^2), "AbsRel" (fraction), "L1" (m)}; L1 and AbsRel use depths clamped along
    the GT rays to ``box`` (for both the GT and the matched prediction).
    """
    _check_points("gt_points", gt_points)
    _check_points("pred_points", pred_points)
    if origin.shape != (3,) or not torch.isfinite(origin).all():
        raise ValueError(f"argument 'origin' must be a finite [3] tensor, got shape {tuple(origin.shape)}")
    origin = origin.to(gt_points)
    gt_vec, pred_vec = gt_points - origin, pred_points.to(gt_points) - origin
    gt_unit, pred_unit = _unit(gt_vec, "gt_points"), _unit(pred_vec, "pred_points")
    _, match = nearest_neighbors(gt_unit, pred_unit, backend)
    exit_depth = box_exit_distance(origin.expand_as(gt_unit), gt_unit, box)
    gt_depth = torch.minimum(gt_vec.norm(dim=1), exit_depth)
    pred_depth = torch.minimum(pred_vec.norm(dim=1)[match], exit_depth)
    l1, absrel = depth_errors(gt_depth, pred_depth)
    return {"NFCD": near_field_chamfer_distance(gt_points, pred_points, box, backend),
            "CD": chamfer_distance(gt_points, pred_points, backend), "AbsRel": absrel, "L1": l1}


@dataclass
class MetricAccumulator:
    """Streams per-frame metrics and reports them per horizon and averaged over all frames.

    ``add`` every frame (no frame is ever dropped: counts are reported with the means); ``summary`` gives
    {"per_horizon": {horizon: {metric: mean, "frames": n}}, "average": {metric: mean, "frames": n}}.
    """

    sums: Dict[str, Dict[str, float]] = field(default_factory=dict)
    counts: Dict[str, int] = field(default_factory=dict)

    def add(self, horizon: str, metrics: Dict[str, float]) -> None:
        bucket = self.sums.setdefault(horizon, {k: 0.0 for k in METRICS})
        for k in METRICS:
            bucket[k] += metrics[k]
        self.counts[horizon] = self.counts.get(horizon, 0) + 1

    def summary(self) -> Dict[str, Dict]:
        if not self.counts:
            raise ValueError("no frame was scored")
        per_horizon = {h: {**{k: s[k] / self.counts[h] for k in METRICS}, "frames": self.counts[h]}
                       for h, s in self.sums.items()}
        total = sum(self.counts.values())
        average = {k: sum(s[k] for s in self.sums.values()) / total for k in METRICS}
        return {"per_horizon": per_horizon, "average": {**average, "frames": total}}

