"""The Argoverse 2 4D occupancy forecasting challenge format: query rays in, submission out, scoring.

A challenge file (query rays, annotations and submissions alike) is

    {"queries": [{"horizon": "3s",
                  "rays": {"<log_id>": {"<frame_id>": [step_0, ..., step_{T-1}], ...}, ...}}]}

where each future step is a list of rows: ``[ox, oy, oz, dx, dy, dz]`` in a query file, ``[ox, oy, oz, dx,
dy, dz, d]`` in an annotation file (``d`` the depth along the unit direction, m), and ``[d]`` in the
official submission (the i-th query ray's expected depth, same order); the 7-number form is also read as
a submission. The 3 s horizon has 5 steps at 0.6 s.

Frame (the challenge's ``generate_groundtruth``): every step of a frame is in the *current* up-LiDAR frame
(the ``up_lidar`` sensor at the frame's sweep), each step's rays share one origin, the up-LiDAR at that
future sweep, and returns on the ego vehicle (x in [-1.75, 3.75], y in [-1.25, 1.25] m in the LiDAR frame)
are removed. ``challenge_frame_rays`` puts a window's rays in that frame, so ``evalkit`` numbers on AV2 are
comparable with the leaderboard.

Files are streamed both ways (``ijson``): reading holds one log at a time, writing a submission one frame.
"""

import itertools
import json
import os
from pathlib import Path
from typing import Callable, Dict, Iterator, List, Sequence, Tuple

import numpy as np
import torch

from uno.data.windows import window_sweeps
from uno.eval.pointcloud_metrics import (
    MODES,
    MetricAccumulator,
    frame_metrics_4docc,
    frame_metrics_4docc_points,
    frame_metrics_evalkit,
)

Frames = Dict[str, List[np.ndarray]]
"""frame id -> per future step float64 [n, 6] (queries), [n, 7] (annotations) or [n, 1] (submissions)."""
Rays = Dict[str, Frames]
"""log id -> frames."""
EGO_BOX = (-1.75, 3.75, -1.25, 1.25)
"""(x_lo, x_hi, y_lo, y_hi) m of the ego vehicle in the up-LiDAR frame, whose returns the challenge removes."""
WIDTHS = (1, 6, 7)
SAME_RAY_TOLERANCE = 1e-3  # a 7-number submission row on the annotation's ray (file rounding allowed)


def _corrupt(path, what: str) -> ValueError:
    return ValueError(f"{path}: {what}")


def _step_array(path, log: str, frame: str, step: int, rows) -> np.ndarray:
    where = f"log {log!r} frame {frame!r} step {step}"
    try:
        a = np.asarray(rows, dtype=np.float64)
    except (TypeError, ValueError):
        raise _corrupt(path, f"{where}: rays must be lists of 1, 6 or 7 numbers") from None
    if a.size == 0:
        return a.reshape(0, 7)
    if a.ndim != 2 or a.shape[1] not in WIDTHS:
        raise _corrupt(path, f"{where}: rays must be lists of 1, 6 or 7 numbers, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise _corrupt(path, f"{where}: non-finite values")
    return a


def _frames(path, log: str, value) -> Frames:
    if not isinstance(value, dict):
        raise _corrupt(path, f"log {log!r}: expected an object of frames")
    out = {}
    for frame, steps in value.items():
        if not isinstance(steps, list):
            raise _corrupt(path, f"log {log!r} frame {frame!r}: expected a list of future steps")
        out[frame] = [_step_array(path, log, frame, t, s) for t, s in enumerate(steps)]
    return out


def iter_logs(path) -> Iterator[Tuple[str, str, Frames]]:
    """Streams a challenge file: yields (horizon, log id, frames) one log at a time, in file order.

    Raises ValueError naming the file (and log, frame, step) for corrupt, truncated or misshapen content.
    """
    import ijson  # only reading challenge files needs it (the forecasting benchmark does not)

    path = Path(path)
    with open(path, "rb") as f:
        events = ijson.parse(f, use_float=True)
        try:
            yield from _logs_of(path, events, ijson.ObjectBuilder)
        except (ijson.JSONError, UnicodeDecodeError) as e:
            raise _corrupt(path, f"not valid JSON (truncated or corrupt?): {e}") from None


def _logs_of(path, events, builder) -> Iterator[Tuple[str, str, Frames]]:
    entries, horizon, waiting = 0, None, []
    first = next(events, None)
    if first is None or first[:2] != ("", "start_map"):
        raise _corrupt(path, "expected an object with a non-empty list 'queries'")
    for prefix, event, value in events:
        if prefix == "queries.item" and event == "start_map":
            entries, horizon, waiting = entries + 1, None, []
        elif prefix == "queries.item" and event == "end_map":
            if horizon is None:
                raise _corrupt(path, "each entry of 'queries' needs a string 'horizon' and an object 'rays'")
            yield from ((horizon, log, frames) for log, frames in waiting)
        elif prefix == "queries.item.horizon":
            if event != "string":
                raise _corrupt(path, "each entry of 'queries' needs a string 'horizon' and an object 'rays'")
            horizon = value
        elif prefix == "queries.item.rays" and event == "start_array":
            raise _corrupt(path, "each entry of 'queries' needs a string 'horizon' and an object 'rays'")
        elif prefix == "queries.item.rays" and event == "map_key":
            value_of = builder()
            depth = 0
            for inner_prefix, inner_event, inner_value in events:
                value_of.event(inner_event, inner_value)
                depth += inner_event in ("start_map", "start_array")
                depth -= inner_event in ("end_map", "end_array")
                if depth == 0:
                    break
            frames = _frames(path, value, value_of.value)
            if horizon is None:  # 'rays' before 'horizon': keep the entry's logs until it is known
                waiting.append((value, frames))
            else:
                yield horizon, value, frames
    if entries == 0:
        raise _corrupt(path, "expected an object with a non-empty list 'queries'")


def read_rays(path) -> Dict[str, Rays]:
    """Reads a whole query, annotation or submission file: {horizon: {log: {frame: [step arrays]}}}."""
    out: Dict[str, Rays] = {}
    for horizon, log, frames in iter_logs(path):
        if log in out.setdefault(horizon, {}):
            raise _corrupt(path, f"log {log!r} appears twice for horizon {horizon!r}")
        out[horizon][log] = frames
    if not out:
        raise _corrupt(path, "expected an object with a non-empty list 'queries'")
    return out


def horizon_seconds(horizon: str) -> float:
    """'3s' -> 3.0."""
    if not horizon.endswith("s"):
        raise ValueError(f"argument 'horizon' must look like '3s', got {horizon!r}")
    return float(horizon[:-1])


def step_label(horizon: str, step: int, n_steps: int) -> str:
    """Label of future step ``step`` of ``n_steps`` evenly spread over ``horizon``: '3s', 0, 5 -> '0.6s'."""
    return f"{horizon_seconds(horizon) * (step + 1) / n_steps:.1f}s"


class SubmissionWriter:
    """Streams a submission JSON: one frame written (and flushed) per ``write``, nothing kept in memory.

    Rows are the official ``[d]`` (default) or, with ``with_rays``, ``[ox, oy, oz, dx, dy, dz, d]``. Frames of
    one log must come together (JSON objects cannot be reopened). The file appears at ``path`` only when the
    writer closes without error; until then it is ``<path>.partial``.

        with SubmissionWriter("submission.json") as w:
            w.write(log_id, frame_id, [depths_step0, ...])   # each [n] depths, or [n, 7] rays with depths
    """

    def __init__(self, path, horizon: str = "3s", decimals: int = 4, with_rays: bool = False):
        horizon_seconds(horizon)
        self.path = Path(path)
        self.partial = self.path.with_name(self.path.name + ".partial")
        self.decimals, self.with_rays = decimals, with_rays
        self._file = open(self.partial, "w")
        self._file.write('{"queries": [{"horizon": %s, "rays": {' % json.dumps(horizon))
        self._log = None
        self._logs_done = set()
        self._frames = set()

    def _rows(self, t: int, step) -> np.ndarray:
        a = np.asarray(step, dtype=np.float64)
        if not np.isfinite(a).all() or not (a.ndim == 2 and a.shape[1] == 7 or (a.ndim == 1 and not self.with_rays)):
            want = "[n, 7] array" if self.with_rays else "[n] array of depths or an [n, 7] array"
            raise ValueError(f"argument 'steps' [{t}] must be a finite {want}, got shape {a.shape}")
        if self.with_rays:
            return a
        return (a[:, 6] if a.ndim == 2 else a).reshape(-1, 1)

    def write(self, log_id: str, frame_id: str, steps: Sequence) -> None:
        """Appends one frame: ``steps`` a list of per-step depths [n] or rays with depths [n, 7]."""
        if log_id != self._log:
            if log_id in self._logs_done:
                raise ValueError(f"argument 'log_id' {log_id!r} was already closed: write each log's frames "
                                 f"together")
        elif frame_id in self._frames:
            raise ValueError(f"argument 'frame_id' {frame_id!r} of log {log_id!r} was already written")
        arrays = [self._rows(t, s) for t, s in enumerate(steps)]
        if log_id != self._log:
            if self._log is not None:
                self._file.write("}, ")
                self._logs_done.add(self._log)
            self._file.write(json.dumps(log_id) + ": {")
            self._log, self._frames = log_id, set()
        sep = ", " if self._frames else ""
        body = ", ".join(json.dumps(np.round(a, self.decimals).tolist()) for a in arrays)
        self._file.write(f"{sep}{json.dumps(frame_id)}: [{body}]")
        self._file.flush()
        self._frames.add(frame_id)

    def close(self) -> Path:
        """Finishes the JSON and moves it to ``path``."""
        self._file.write("}" if self._log is not None else "")
        self._file.write("}}]}")
        self._file.close()
        os.replace(self.partial, self.path)
        return self.path

    def abort(self) -> None:
        """Drops the partial file."""
        self._file.close()
        self.partial.unlink(missing_ok=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abort()


DepthFn = Callable[[str, str, List[np.ndarray]], List[np.ndarray]]
"""(log id, frame id, per-step query rays [n, 6]) -> per-step depths [n] (m)."""


def write_submission(queries_path, out_path, depth_fn: DepthFn, decimals: int = 4,
                     with_rays: bool = False) -> Path:
    """Answers every query ray of ``queries_path`` with ``depth_fn``, streaming both files (one log read,
    one frame written at a time); rows ``[d]`` (official) or, ``with_rays``, 7 numbers.

    Only the first horizon of the file is answered (the challenge has one, '3s').
    """
    logs = iter_logs(queries_path)
    first = next(logs, None)
    if first is None:
        raise _corrupt(queries_path, "expected an object with a non-empty list 'queries'")
    horizon = first[0]
    with SubmissionWriter(out_path, horizon, decimals, with_rays) as w:
        for h, log, frames in itertools.chain([first], logs):
            if h != horizon:
                break
            for frame, steps in frames.items():
                depths = depth_fn(log, frame, [s[:, :6] for s in steps])
                if len(depths) != len(steps):
                    raise ValueError(f"depth_fn returned {len(depths)} steps for log {log!r} frame {frame!r}, "
                                     f"expected {len(steps)}")
                rows = []
                for t, (s, d) in enumerate(zip(steps, depths)):
                    d = np.asarray(d, dtype=np.float64).reshape(-1)
                    if d.shape[0] != s.shape[0]:
                        raise ValueError(f"depth_fn returned {d.shape[0]} depths for log {log!r} frame "
                                         f"{frame!r} step {t}, which has {s.shape[0]} query rays")
                    rows.append(np.concatenate([s[:, :6], d[:, None]], axis=1))
                w.write(log, frame, rows)
    return Path(out_path)


def _same_rays(gt: np.ndarray, pred: np.ndarray) -> bool:
    return pred.shape == gt.shape and bool(np.allclose(pred[:, :6], gt[:, :6], atol=SAME_RAY_TOLERANCE))


def _frame_metrics(gt: np.ndarray, pred: np.ndarray, mode: str, where: str):
    """A frame's metrics: by index when the submission gives depths ``[d]`` or the evalkit mode scores it,
    or its 7-number rows lie on the annotation's rays; else (4d-occ only) as a free cloud."""
    gt_t, pred_t = torch.from_numpy(gt), torch.from_numpy(pred)
    by_index = pred.shape[1] == 1 or mode == "evalkit" or _same_rays(gt, pred)
    if by_index:
        if pred.shape[0] != gt.shape[0]:
            raise ValueError(f"{where}: the submission has {pred.shape[0]} rays, the annotation {gt.shape[0]}")
        score = frame_metrics_evalkit if mode == "evalkit" else frame_metrics_4docc
        return score(gt_t[:, :3], gt_t[:, 3:6], gt_t[:, 6], pred_t[:, -1])
    gt_points = gt_t[:, :3] + gt_t[:, 3:6] * gt_t[:, 6:7]
    pred_points = pred_t[:, :3] + pred_t[:, 3:6] * pred_t[:, 6:7]
    return frame_metrics_4docc_points(gt_t[:, :3].mean(dim=0), gt_points, pred_points)


class _LogFinder:
    """The submission's logs by id while streaming it: reads ahead (keeping the skipped logs) only when the
    submission's log order differs from the annotation's."""

    def __init__(self, path):
        self.path, self._logs, self._ahead, self.read_ahead = path, iter_logs(path), {}, 0

    def get(self, horizon: str, log: str) -> Frames:
        if (horizon, log) in self._ahead:
            return self._ahead.pop((horizon, log))
        for h, other, frames in self._logs:
            if (h, other) == (horizon, log):
                return frames
            self._ahead[(h, other)] = frames
            self.read_ahead += 1
        raise ValueError(f"{self.path}: log {log!r} missing from the submission (horizon {horizon!r})")

    def rest(self) -> List[Tuple[str, str]]:
        return list(self._ahead) + [(h, log) for h, log, _ in self._logs]


def score_submission(annotation_path, submission_path, mode: str = "evalkit") -> Dict[str, Dict]:
    """Scores a submission against an annotation file, every annotated log, frame and step, streaming both.

    The annotation has 7-number rows; the submission ``[d]`` rows (paired with the annotation's rays by
    index) or 7-number rows. ``mode`` "evalkit" (the challenge's scoring) or "4d-occ" (``pointcloud_metrics``;
    a 7-number submission on other rays is scored as a free cloud from the step's origin). A missing log,
    frame or step, or a ray count that differs where rays pair by index, raises ValueError naming it.
    Returns {horizon: MetricAccumulator.summary() with per-step labels, plus "annotation", "mode",
    "extra_submission_logs" (logs the annotation lacks), "submission_read_ahead" (logs held while
    searching)}.
    """
    if mode not in MODES:
        raise ValueError(f"argument 'mode' must be one of {MODES}, got {mode!r}")
    finder, acc = _LogFinder(submission_path), {}
    for horizon, log, gt_frames in iter_logs(annotation_path):
        try:
            pd_frames = finder.get(horizon, log)
        except ValueError:
            if not any(h == horizon for h, _ in finder.rest()):
                raise ValueError(f"{submission_path}: no entry for horizon {horizon!r}") from None
            raise
        for frame, gt_steps in gt_frames.items():
            where = f"{submission_path}: log {log!r} frame {frame!r}"
            if frame not in pd_frames:
                raise ValueError(f"{where}: missing from the submission")
            pd_steps = pd_frames[frame]
            if len(pd_steps) != len(gt_steps):
                raise ValueError(f"{where}: {len(pd_steps)} future steps, the annotation has {len(gt_steps)}")
            for t, (gt, pred) in enumerate(zip(gt_steps, pd_steps)):
                if gt.shape[1] != 7 or gt.shape[0] == 0:
                    raise ValueError(f"{annotation_path}: log {log!r} frame {frame!r} step {t}: annotations "
                                     f"need at least one ray of 7 numbers")
                if pred.shape[1] == 6:
                    raise ValueError(f"{where} step {t}: rays need a depth ([d] or 7 numbers)")
                acc.setdefault(horizon, MetricAccumulator()).add(
                    step_label(horizon, t, len(gt_steps)), _frame_metrics(gt, pred, mode, f"{where} step {t}"))
        extra = sorted(set(pd_frames) - set(gt_frames))
        if extra:
            raise ValueError(f"{submission_path}: log {log!r} has frames the annotation lacks: {extra[:5]}")
    if not acc:
        raise ValueError(f"{annotation_path}: no annotated frame")
    rest = finder.rest()
    return {h: {**a.summary(), "annotation": str(annotation_path), "mode": mode,
                "extra_submission_logs": sorted(log for hh, log in rest if hh == h),
                "submission_read_ahead": finder.read_ahead} for h, a in acc.items()}


class ChallengeFrame:
    """Puts a window's future rays in the challenge's frame (module docstring), for ``forecast``'s scoring.

    ``frame(index, rays)`` with ``rays`` of ``uno.data.rays.future_rays`` (ego frame at t') returns (rays,
    score_transform): the same returns with each sweep's rays from one origin, the up-LiDAR at that sweep's
    timestamp (still in the ego frame at t', so every method predicts on them as on any ray), returns on
    the ego vehicle removed, and the [4, 4] transform to the current up-LiDAR frame in which the near field
    is boxed and the clouds are scored. ``dataset`` is a ``WindowDataset`` of logs with an "up_lidar".
    """

    def __init__(self, dataset, sensor: str = "up_lidar"):
        self.dataset, self.sensor = dataset, sensor

    def _lidar(self, log) -> np.ndarray:
        if self.sensor not in log.sensor_names:
            raise ValueError(f"log {log.log_id}: no sensor {self.sensor!r} for the challenge frame "
                             f"(sensors {log.sensor_names})")
        return log.extrinsics[log.sensor_names.index(self.sensor)]

    def __call__(self, index: int, rays: Dict[str, torch.Tensor]):
        li, ref = self.dataset.index[index]
        log = self.dataset.logs[li]
        ego_lidar = self._lidar(log)
        ts = log.sweep_timestamps_ns
        _, future = window_sweeps(ts, ref, self.dataset.cfg)
        ref_inv = np.linalg.inv(log.poses.matrix(ts[ref]))
        device, dtype = rays["origins"].device, rays["origins"].dtype
        points = rays["origins"] + rays["directions"] * rays["depth"][:, None]
        keep = torch.zeros_like(rays["depth"], dtype=torch.bool)
        origins = torch.empty_like(rays["origins"])
        for k in torch.unique(rays["sweep"]).tolist():
            lidar_k = ref_inv @ log.poses.matrix(ts[future[k - 1]]) @ ego_lidar  # ego(t') <- up-LiDAR at sweep k
            sel = rays["sweep"] == k
            local = (points[sel].double().cpu().numpy() - lidar_k[:3, 3]) @ lidar_k[:3, :3]
            on_ego = ((local[:, 0] >= EGO_BOX[0]) & (local[:, 0] <= EGO_BOX[1])
                      & (local[:, 1] >= EGO_BOX[2]) & (local[:, 1] <= EGO_BOX[3]))
            keep[sel] = torch.from_numpy(~on_ego).to(device)
            origins[sel] = torch.tensor(lidar_k[:3, 3], dtype=dtype, device=device)
        vec = points - origins
        depth = vec.norm(dim=1)
        keep &= depth > 0
        out = {**{k: v[keep] for k, v in rays.items()}, "origins": origins[keep],
               "directions": vec[keep] / depth[keep, None], "depth": depth[keep]}
        return out, torch.tensor(np.linalg.inv(ego_lidar), dtype=dtype, device=device)
