"""The Argoverse 2 4D occupancy forecasting challenge format: query rays in, submission out, scoring.

A challenge file (query rays, annotations and submissions alike) is

    {"queries": [{"horizon": "3s",
                  "rays": {"<log_id>": {"<frame_id>": [step_0, ..., step_{T-1}], ...}, ...}}]}

where each future step is a list of rays ``[ox, oy, oz, dx, dy, dz]`` (query files) or
``[ox, oy, oz, dx, dy, dz, d]`` (annotations and submissions: ``d`` the depth along the unit direction, m).
The 3 s horizon has 5 steps at 0.6 s. Reading holds one file in memory (query and annotation files are
random 10-20 % subsets of the points); writing a submission streams one frame at a time.
"""

import json
import os
from pathlib import Path
from typing import Callable, Dict, List, Sequence

import numpy as np
import torch

from uno.eval.pointcloud_metrics import (MODES, MetricAccumulator, frame_metrics_4docc,
                                         frame_metrics_evalkit)

Rays = Dict[str, Dict[str, List[np.ndarray]]]
"""log id -> frame id -> per future step float64 [n, 6] (queries) or [n, 7] (with depths)."""


def _corrupt(path, what: str) -> ValueError:
    return ValueError(f"{path}: {what}")


def _step_array(path, log: str, frame: str, step: int, rows) -> np.ndarray:
    where = f"log {log!r} frame {frame!r} step {step}"
    try:
        a = np.asarray(rows, dtype=np.float64)
    except (TypeError, ValueError):
        raise _corrupt(path, f"{where}: rays must be lists of 6 or 7 numbers") from None
    if a.size == 0:
        return a.reshape(0, 7)
    if a.ndim != 2 or a.shape[1] not in (6, 7):
        raise _corrupt(path, f"{where}: rays must be lists of 6 or 7 numbers, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise _corrupt(path, f"{where}: non-finite values")
    return a


def read_rays(path) -> Dict[str, Rays]:
    """Reads a query, annotation or submission file: {horizon: {log: {frame: [step arrays]}}}.

    Raises ValueError naming the file (and log, frame, step) for corrupt, truncated or misshapen content.
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            doc = json.load(f)
    except json.JSONDecodeError as e:
        raise _corrupt(path, f"not valid JSON (truncated or corrupt?): {e}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("queries"), list) or not doc["queries"]:
        raise _corrupt(path, "expected an object with a non-empty list 'queries'")
    out = {}
    for entry in doc["queries"]:
        if not isinstance(entry, dict) or not isinstance(entry.get("horizon"), str) \
                or not isinstance(entry.get("rays"), dict):
            raise _corrupt(path, "each entry of 'queries' needs a string 'horizon' and an object 'rays'")
        rays = {}
        for log, frames in entry["rays"].items():
            if not isinstance(frames, dict):
                raise _corrupt(path, f"log {log!r}: expected an object of frames")
            rays[log] = {}
            for frame, steps in frames.items():
                if not isinstance(steps, list):
                    raise _corrupt(path, f"log {log!r} frame {frame!r}: expected a list of future steps")
                rays[log][frame] = [_step_array(path, log, frame, t, s) for t, s in enumerate(steps)]
        out[entry["horizon"]] = rays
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

    Frames of one log must come together (JSON objects cannot be reopened). The file appears at ``path``
    only when the writer closes without error; until then it is ``<path>.partial``.

        with SubmissionWriter("submission.json") as w:
            w.write(log_id, frame_id, [rays_with_depth_step0, ...])   # each [n, 7]
    """

    def __init__(self, path, horizon: str = "3s", decimals: int = 4):
        horizon_seconds(horizon)
        self.path = Path(path)
        self.partial = self.path.with_name(self.path.name + ".partial")
        self.decimals = decimals
        self._file = open(self.partial, "w")
        self._file.write('{"queries": [{"horizon": %s, "rays": {' % json.dumps(horizon))
        self._log = None
        self._logs_done = set()
        self._frames = set()

    def write(self, log_id: str, frame_id: str, steps: Sequence) -> None:
        """Appends one frame: ``steps`` a list of per-step [n, 7] arrays (origin, unit direction, depth)."""
        if log_id != self._log:
            if log_id in self._logs_done:
                raise ValueError(f"argument 'log_id' {log_id!r} was already closed: write each log's frames "
                                 f"together")
            if self._log is not None:
                self._file.write("}, ")
                self._logs_done.add(self._log)
            self._file.write(json.dumps(log_id) + ": {")
            self._log, self._frames = log_id, set()
        elif frame_id in self._frames:
            raise ValueError(f"argument 'frame_id' {frame_id!r} of log {log_id!r} was already written")
        arrays = [np.asarray(s, dtype=np.float64) for s in steps]
        for t, a in enumerate(arrays):
            if a.ndim != 2 or a.shape[1] != 7 or not np.isfinite(a).all():
                raise ValueError(f"argument 'steps' [{t}] must be a finite [n, 7] array, got shape {a.shape}")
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


def write_submission(queries_path, out_path, depth_fn: DepthFn, decimals: int = 4) -> Path:
    """Answers every query ray of ``queries_path`` with ``depth_fn`` and streams the submission to ``out_path``.

    Only the first horizon entry is answered (the challenge has one, '3s').
    """
    horizon, rays = next(iter(read_rays(queries_path).items()))
    with SubmissionWriter(out_path, horizon, decimals) as w:
        for log, frames in rays.items():
            for frame, steps in frames.items():
                depths = depth_fn(log, frame, [s[:, :6] for s in steps])
                if len(depths) != len(steps):
                    raise ValueError(f"depth_fn returned {len(depths)} steps for log {log!r} frame {frame!r}, "
                                     f"expected {len(steps)}")
                w.write(log, frame, [np.concatenate([s[:, :6], np.asarray(d, dtype=np.float64).reshape(-1, 1)],
                                                    axis=1) for s, d in zip(steps, depths)])
    return Path(out_path)


def _frame_metrics(gt: np.ndarray, pred: np.ndarray, mode: str, where: str) -> Dict[str, float]:
    gt_t, pred_t = torch.from_numpy(gt), torch.from_numpy(pred)
    if mode == "evalkit":
        if pred.shape[0] != gt.shape[0]:
            raise ValueError(f"{where}: the submission has {pred.shape[0]} rays, the annotation {gt.shape[0]}")
        return frame_metrics_evalkit(gt_t[:, :3], gt_t[:, 3:6], gt_t[:, 6], pred_t[:, 6])
    gt_points = gt_t[:, :3] + gt_t[:, 3:6] * gt_t[:, 6:7]
    pred_points = pred_t[:, :3] + pred_t[:, 3:6] * pred_t[:, 6:7]
    return frame_metrics_4docc(gt_t[:, :3].mean(dim=0), gt_points, pred_points)


def score_submission(annotation_path, submission_path, mode: str = "evalkit") -> Dict[str, Dict]:
    """Scores a submission against an annotation file, every annotated frame and step.

    ``mode`` "evalkit" (the challenge's scoring: depth per annotated ray) or "4d-occ" (the submission's rays
    may differ; matched by direction from the sweep origin, see ``pointcloud_metrics``). Returns
    {horizon: MetricAccumulator.summary() with per-step labels, plus "annotation", "mode"}.
    """
    if mode not in MODES:
        raise ValueError(f"argument 'mode' must be one of {MODES}, got {mode!r}")
    annotations, submission = read_rays(annotation_path), read_rays(submission_path)
    results = {}
    for horizon, gt_rays in annotations.items():
        if horizon not in submission:
            raise ValueError(f"{submission_path}: no entry for horizon {horizon!r}")
        pd_rays, acc = submission[horizon], MetricAccumulator()
        for log, frames in gt_rays.items():
            for frame, gt_steps in frames.items():
                where = f"{submission_path}: log {log!r} frame {frame!r}"
                if frame not in pd_rays.get(log, {}):
                    raise ValueError(f"{where}: missing from the submission")
                pd_steps = pd_rays[log][frame]
                if len(pd_steps) != len(gt_steps):
                    raise ValueError(f"{where}: {len(pd_steps)} future steps, the annotation has {len(gt_steps)}")
                for t, (gt, pred) in enumerate(zip(gt_steps, pd_steps)):
                    if gt.shape[1] != 7 or gt.shape[0] == 0:
                        raise ValueError(f"{annotation_path}: log {log!r} frame {frame!r} step {t}: "
                                         f"annotations need at least one ray of 7 numbers")
                    if pred.shape[1] != 7 or pred.shape[0] == 0:
                        raise ValueError(f"{where} step {t}: rays need a depth (7 numbers)")
                    metrics = _frame_metrics(gt, pred, mode, f"{where} step {t}")
                    acc.add(step_label(horizon, t, len(gt_steps)), metrics)
        results[horizon] = {**acc.summary(), "annotation": str(annotation_path), "mode": mode}
    return results
