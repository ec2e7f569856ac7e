"""BEV semantic occupancy labels: is (x, y) inside a box of class c at time t?

Frames and units: the ego frame at the window's reference time t' (x forward, y left, metres); t in
seconds after t'. A box is its BEV footprint: centre (x, y), heading yaw, length along the heading and
width; the boundary counts as inside.

Boxes move along their tracks between *knots*, the instants at which they are known:

- annotated logs (Argoverse 2): the annotation timestamps. Between two consecutive knots a track's box is
  interpolated linearly (centre, length, width; yaw along the shorter arc); a track annotated at only one
  of the two knots has no box in between (it is not invented), and at a knot itself every box annotated
  there counts.
- the synthetic world: its agents' trajectory samples (every ``trajectory_dt_s``), between which the
  world itself moves agents linearly in position and unwrapped yaw, so the interpolated boxes *are* the
  agents' boxes at every t: exact labels.

Classes are groups of a dataset's categories (``CLASS_GROUPS``); the default is the paper's one "vehicle"
class (ImplicitO's protocol: on AV2 the union of the eleven vehicle categories the paper lists, on the
synthetic world car, truck and bus).
"""

from dataclasses import dataclass
from typing import Dict, Mapping, Sequence, Tuple, Union

import numpy as np
import torch
from scipy.spatial import cKDTree

from uno.data.log import Log
from uno.data.transforms import se3_inverse, transform_points, yaw_of

CLASS_GROUPS: Dict[str, Dict[str, Tuple[str, ...]]] = {
    "vehicle": {
        "av2": ("REGULAR_VEHICLE", "LARGE_VEHICLE", "BUS", "BOX_TRUCK", "TRUCK", "VEHICULAR_TRAILER",
                "TRUCK_CAB", "SCHOOL_BUS", "ARTICULATED_BUS", "RAILED_VEHICLE", "MESSAGE_BOARD_TRAILER"),
        "synthetic": ("car", "truck", "bus"),
    },
    "pedestrian": {"av2": ("PEDESTRIAN",), "synthetic": ("pedestrian",)},
    "cyclist": {"av2": ("BICYCLIST", "MOTORCYCLIST", "WHEELED_RIDER"), "synthetic": ("cyclist",)},
}
DEFAULT_CLASSES = ("vehicle",)
ClassSpec = Union[Sequence[str], Mapping[str, Sequence[str]]]


class LabelError(ValueError):
    """BEV labels asked of data that cannot give them (no annotations, a time they do not cover)."""


def resolve_classes(classes: ClassSpec, category_names: Sequence[str], dataset: str
                    ) -> Tuple[Tuple[str, ...], np.ndarray]:
    """(class names, group [len(category_names)] int64: the class of each category or -1).

    ``classes`` is a list of group names of ``CLASS_GROUPS`` or a mapping {class name: [categories]}.
    """
    if isinstance(classes, Mapping):
        groups = {str(k): tuple(v) for k, v in classes.items()}
    else:
        groups = {}
        for name in classes:
            if name not in CLASS_GROUPS or dataset not in CLASS_GROUPS[name]:
                raise ValueError(f"argument 'classes': no group {name!r} for dataset {dataset!r}; known groups "
                                 f"{sorted(CLASS_GROUPS)}, or give a mapping {{class: [categories]}}")
            groups[name] = CLASS_GROUPS[name][dataset]
    if not groups:
        raise ValueError("argument 'classes' is empty")
    index = {c: i for i, c in enumerate(category_names)}
    group = np.full(len(category_names), -1, np.int64)
    for g, (name, members) in enumerate(groups.items()):
        unknown = [m for m in members if m not in index]
        if unknown:
            raise ValueError(f"argument 'classes': class {name!r} names categories {unknown} that dataset "
                             f"{dataset!r} does not have (it has {list(category_names)})")
        for m in members:
            if group[index[m]] >= 0:
                raise ValueError(f"argument 'classes': category {m!r} is in two classes")
            group[index[m]] = g
    return tuple(groups), group


@dataclass
class BoxTracks:
    """Boxes at knots, in the ego frame at t'.

    times: float64 [K] knot times (s after t'), strictly increasing, K >= 2;
    knot, track, label: int64 [M] each box's knot, track id and class (index into the class list);
    pose: float64 [M, 5] (x, y, yaw, length, width), metres and radians.
    """

    times: np.ndarray
    knot: np.ndarray
    track: np.ndarray
    label: np.ndarray
    pose: np.ndarray

    def __post_init__(self):
        if len(self.times) < 2 or np.any(np.diff(self.times) <= 0):
            raise ValueError(f"BoxTracks: argument 'times' must be >= 2 increasing knots, got {self.times}")

    def boxes_at(self, t: float) -> Tuple[np.ndarray, np.ndarray]:
        """(pose [N, 5], label [N]) of the boxes at time t (s), as the module says."""
        k = int(_interval(self.times, np.array([t], np.float64))[0])
        seg = self.segments()
        keep = seg["interval"] == k
        w = np.full(int(keep.sum()), (t - self.times[k]) / (self.times[k + 1] - self.times[k]))
        poses, labels = [_lerp_pose(seg["start"][keep], seg["end"][keep], w)], [seg["label"][keep]]
        for j in np.flatnonzero(self.times == t):
            poses.append(self.pose[self.knot == j])
            labels.append(self.label[self.knot == j])
        return np.concatenate(poses), np.concatenate(labels)

    def segments(self) -> Dict[str, np.ndarray]:
        """Every track's box at knots k and k + 1 when annotated at both: start, end [S, 5] poses,
        interval [S] (= k) and label [S]."""
        n = len(self.times)
        key = self.track * n + self.knot
        if len(key) == 0:
            return {"start": np.zeros((0, 5)), "end": np.zeros((0, 5)), "interval": np.zeros(0, np.int64),
                    "label": np.zeros(0, np.int64)}
        order = np.argsort(key, kind="stable")
        partner = order[np.minimum(np.searchsorted(key[order], key + 1), len(key) - 1)]
        ok = (key[partner] == key + 1) & (self.knot < n - 1)
        return {"start": self.pose[ok], "end": self.pose[partner[ok]], "interval": self.knot[ok],
                "label": self.label[ok]}


def _interval(times: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index k of the knot interval [times[k], times[k + 1]] holding each t; a clear error outside."""
    lo, hi = times[0], times[-1]
    bad = (t < lo - 1e-9) | (t > hi + 1e-9) | ~np.isfinite(t)  # 1 ns: timestamps are integer ns
    if np.any(bad):
        raise LabelError(f"BEV labels asked at t = {float(t[bad][0]):g} s, outside the annotated span "
                         f"[{lo:g}, {hi:g}] s of the window")
    return np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)


def _lerp_pose(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Poses [N, 5] between a and b [N, 5] at fractions w [N]; yaw along the shorter arc."""
    out = a + (b - a) * w[:, None]
    out[:, 2] = a[:, 2] + (np.mod(b[:, 2] - a[:, 2] + np.pi, 2 * np.pi) - np.pi) * w
    return out


def inside_boxes(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """bool [N]: points xy [N, 2] inside footprints pose [N, 5], boundary included."""
    dx, dy = xy[:, 0] - pose[:, 0], xy[:, 1] - pose[:, 1]
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    return (np.abs(c * dx + s * dy) <= pose[:, 3] / 2) & (np.abs(-s * dx + c * dy) <= pose[:, 4] / 2)


def bev_labels(tracks: BoxTracks, queries: torch.Tensor, classes: int) -> torch.Tensor:
    """bool [Q, classes] on the queries' device: is each query (x, y, t) [Q, 3] (metres, s after t')
    inside a box of each class (module docstring).

    Exact float64 tests on candidate (box, query) pairs: per knot interval, a k-d tree of its queries
    (scipy cKDTree) returns those within each moving box's bounding circle over the interval.
    """
    if queries.dim() != 2 or queries.shape[1] != 3:
        raise ValueError(f"bev_labels: argument 'queries' must be [Q, 3] (x, y, t), got {tuple(queries.shape)}")
    q = queries.detach().cpu().double().numpy()
    k = _interval(tracks.times, q[:, 2])
    out = np.zeros((len(q), classes), bool)
    seg = tracks.segments()
    by_interval = np.argsort(k, kind="stable")
    bounds = np.searchsorted(k[by_interval], np.arange(len(tracks.times)))
    seg_order = np.argsort(seg["interval"], kind="stable")
    seg_bounds = np.searchsorted(seg["interval"][seg_order], np.arange(len(tracks.times)))
    w_of = np.clip((q[:, 2] - tracks.times[k]) / (tracks.times[k + 1] - tracks.times[k]), 0.0, 1.0)
    for j in range(len(tracks.times) - 1):
        rows = by_interval[bounds[j]:bounds[j + 1]]
        keep = seg_order[seg_bounds[j]:seg_bounds[j + 1]]
        _mark(out, q, rows, seg["start"][keep], seg["end"][keep], seg["label"][keep], w_of)
    for j in np.flatnonzero(np.isin(tracks.times, q[:, 2])):  # queries at a knot: its own boxes too
        rows = np.flatnonzero(q[:, 2] == tracks.times[j])
        on = tracks.knot == j
        _mark(out, q, rows, tracks.pose[on], tracks.pose[on], tracks.label[on], np.zeros(len(q)))
    return torch.from_numpy(out).to(queries.device)


def _mark(out: np.ndarray, q: np.ndarray, rows: np.ndarray, a: np.ndarray, b: np.ndarray, label: np.ndarray,
          w_of: np.ndarray) -> None:
    """Sets out[row, label] for the queries ``rows`` inside boxes moving from poses a to b [S, 5]."""
    if len(rows) == 0 or len(a) == 0:
        return
    centre = (a[:, :2] + b[:, :2]) / 2
    radius = np.hypot(*(a[:, :2] - b[:, :2]).T) / 2 + np.hypot(np.maximum(a[:, 3], b[:, 3]),
                                                               np.maximum(a[:, 4], b[:, 4])) / 2
    hits = cKDTree(q[rows, :2]).query_ball_point(centre, radius * (1 + 1e-9) + 1e-9)
    counts = np.fromiter((len(h) for h in hits), np.int64, len(hits))
    if counts.sum() == 0:
        return
    box = np.repeat(np.arange(len(a)), counts)
    row = rows[np.concatenate([np.asarray(h, np.int64) for h in hits])]
    inside = inside_boxes(q[row, :2], _lerp_pose(a[box], b[box], w_of[row]))
    out[row[inside], label[box[inside]]] = True


# --- sources of tracks -----------------------------------------------------------------------------

def annotation_tracks(log: Log, ref: int, horizon_s: float, group: np.ndarray) -> BoxTracks:
    """The annotated boxes of ``log`` around sweep ``ref`` covering [0, horizon_s] s after it.

    ``group`` [len(log.class_names)] maps categories to classes (-1: not labelled), see
    :func:`resolve_classes`. Raises :class:`LabelError` for a log without annotations or one whose
    annotations do not cover the window.
    """
    if log.boxes is None:
        raise LabelError(f"log {log.log_id} ({log.dataset}) has no box annotations, so it has no BEV labels "
                         f"(AV2: the Sensor dataset's annotations.feather)")
    b = log.boxes
    t_ref = int(log.sweep_timestamps_ns[ref])
    stamps = np.unique(b.timestamps_ns)
    rel = (stamps - t_ref) / 1e9
    first, last = np.searchsorted(rel, 0.0, side="right") - 1, np.searchsorted(rel, horizon_s, side="left")
    if first < 0 or last >= len(rel):
        raise LabelError(f"log {log.log_id}: its annotations span [{rel[0]:g}, {rel[-1]:g}] s around sweep "
                         f"{ref}; BEV labels need [0, {horizon_s:g}] s")
    stamps = stamps[first:last + 1]
    ref_inv = se3_inverse(log.poses.matrix(t_ref))
    poses, knots, tracks, labels = [], [], [], []
    for j, ts in enumerate(stamps):
        idx = np.flatnonzero((b.timestamps_ns == ts) & (group[b.class_id] >= 0))
        T = ref_inv @ log.poses.matrix(int(ts))
        centre = transform_points(T, b.center[idx])
        poses.append(np.column_stack([centre[:, :2], b.yaw[idx] + yaw_of(T[:3, :3]), b.size[idx, :2]]))
        knots.append(np.full(len(idx), j))
        tracks.append(b.track_id[idx])
        labels.append(group[b.class_id[idx]])
    return BoxTracks((stamps - t_ref) / 1e9, np.concatenate(knots), np.concatenate(tracks),
                     np.concatenate(labels), np.concatenate(poses).reshape(-1, 5))


def synthetic_tracks(world, log: Log, ref: int, horizon_s: float, group: np.ndarray,
                     reach_m: float = 200.0) -> BoxTracks:
    """The exact agent boxes of a synthetic ``world`` (whose log is ``log``) around sweep ``ref``.

    Knots are the world's trajectory samples from the last one at or before t' to the first at or after
    t' + horizon_s; agents farther than ``reach_m`` from the ego at t' at every knot are left out.
    """
    traj = world.agents
    t_ref = int(log.sweep_timestamps_ns[ref])
    t0 = t_ref / 1e9
    k_lo = int(np.floor(t0 / traj.dt + 1e-9))
    k_hi = int(np.ceil((t0 + horizon_s) / traj.dt - 1e-9))
    if k_lo < 0 or k_hi > traj.x.shape[1] - 1:
        raise LabelError(f"log {log.log_id}: sweep {ref} + {horizon_s:g} s runs past the synthetic trajectories")
    k_hi = max(k_hi, k_lo + 1)
    knots = np.arange(k_lo, k_hi + 1)
    T = se3_inverse(log.poses.matrix(t_ref))
    x, y, yaw = traj.x[:, knots], traj.y[:, knots], traj.yaw[:, knots]          # [A, K] world frame
    ex, ey = T[0, 0] * x + T[0, 1] * y + T[0, 3], T[1, 0] * x + T[1, 1] * y + T[1, 3]
    agents = np.flatnonzero((group[world.agent_class] >= 0) & (np.hypot(ex, ey).min(1) < reach_m))
    a, j = np.repeat(agents, len(knots)), np.tile(np.arange(len(knots)), len(agents))
    pose = np.column_stack([ex[a, j], ey[a, j], yaw[a, j] + yaw_of(T[:3, :3]), world.agent_size[a, 0],
                            world.agent_size[a, 1]])
    times = (np.round(knots * traj.dt * 1e9).astype(np.int64) - t_ref) / 1e9  # t' itself is exactly 0
    return BoxTracks(times, j, a, group[world.agent_class[a]], pose)
