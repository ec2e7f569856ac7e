"""Geometric 4D occupancy recall (uno.eval.recall, uno.eval.visibility): the threshold search and the
per-class recall against brute force in the test, box cells against a test of every cell, labels of
a hand-made window, bad input."""

import math

import numpy as np
import pytest
import torch


from uno.eval import recall as R
from uno.eval.visibility import EvalGrid, check_memory, sweep_times

from conftest import cuda_only


# --------------------------------------------------------------------------- threshold search


def brute_force_operating_point(scores, positive, precision):
    """Every distinct score as a threshold, precision and recall counted by plain loops."""
    best = None
    best_precision = 0.0
    for tau in sorted(set(scores.tolist())):
        picked = [y for s, y in zip(scores.tolist(), positive.tolist()) if s >= tau]
        p = sum(picked) / len(picked)
        best_precision = max(best_precision, p)
        if p >= precision and best is None:  # ascending tau: the first is the lowest
            best = (tau, p, sum(picked) / positive.sum())
    return best, best_precision


def test_known_operating_point():
    # Descending: 0.9 P, 0.85 N, 0.8 P, 0.6 P, 0.5 N, 0.3 N -> precision 1, 1/2, 2/3, 3/4, 3/5, 1/2.
    scores = np.array([0.9, 0.8, 0.6, 0.85, 0.5, 0.3])
    positive = np.array([1, 1, 1, 0, 0, 0], bool)
    point = R.threshold_at_precision(scores, positive, 0.7)
    assert point == R.OperatingPoint(0.6, 0.75, 1.0, True)
    # Precision is not monotone: 0.7 is reached at 0.9 and at 0.6, and 0.6 (more recall) wins;
    # at 0.8 neither 0.85 nor 0.8 reaches it.
    assert R.threshold_at_precision(scores, positive, 0.76) == R.OperatingPoint(0.9, 1.0, 1 / 3, True)


def test_never_reached_reports_the_best_precision():
    scores = np.array([0.1, 0.2, 0.9, 0.8, 0.7])
    positive = np.array([1, 1, 0, 0, 1], bool)
    point = R.threshold_at_precision(scores, positive, 0.7)
    assert point == R.OperatingPoint(None, 0.6, 0.0, False)  # best: all five, 3 / 5
    labels = np.array([0, 1, -1, -1, 0])
    per_class = R.recall_per_class(scores, labels, 3, point)
    assert per_class[0] == {"recall": 0.0, "positives": 2}
    assert math.isnan(per_class[2]["recall"]) and per_class[2]["positives"] == 0


@pytest.mark.parametrize("seed", range(6))
def test_threshold_and_recall_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    n = 300
    labels = rng.integers(-1, 3, n)  # -1 negative, classes 0..2
    positive = labels >= 0
    # Informative scores, rounded so that many tie.
    scores = np.round(np.clip(rng.normal(0.3 + 0.4 * positive, 0.25), 0, 1), 2)
    precision = [0.5, 0.7, 0.9][seed % 3]
    point = R.threshold_at_precision(scores, positive, precision)
    expected, best_precision = brute_force_operating_point(scores, positive, precision)
    if expected is None:
        assert not point.reached and point.precision == pytest.approx(best_precision)
    else:
        assert point.reached
        assert point.threshold == expected[0]
        assert point.precision == pytest.approx(expected[1]) and point.recall == pytest.approx(expected[2])
        for c, r in R.recall_per_class(scores, labels, 3, point).items():
            mine = [s for s, y in zip(scores.tolist(), labels.tolist()) if y == c]
            assert r["positives"] == len(mine)
            assert r["recall"] == pytest.approx(sum(s >= expected[0] for s in mine) / len(mine))


def test_all_tied_scores_are_one_threshold():
    scores = np.full(10, 0.5)
    positive = np.arange(10) < 8
    assert R.threshold_at_precision(scores, positive, 0.7) == R.OperatingPoint(0.5, 0.8, 1.0, True)
    assert not R.threshold_at_precision(scores, positive, 0.81).reached


# --------------------------------------------------------------------------- bootstrap


def brute_force_at_edges(scores, labels, num_classes, precision):
    """Thresholds at every bin edge of R.SCORE_BINS, counted by plain comparisons: the lowest reaching
    ``precision``; (recall, per-class recall) there, 0 when none does."""
    evaluated = labels >= -1
    s, y = scores[evaluated], labels[evaluated]
    for tau in R.SCORE_BINS[:-1]:  # ascending: the first that reaches it is the lowest
        picked = s >= tau
        if picked.sum() and (y[picked] >= 0).sum() / picked.sum() >= precision:
            per_class = [((s >= tau) & (y == c)).sum() / (y == c).sum() if (y == c).any() else np.nan
                         for c in range(num_classes)]
            return ((s >= tau) & (y >= 0)).sum() / (y >= 0).sum(), np.array(per_class)
    return 0.0, np.array([0.0 if (y == c).any() else np.nan for c in range(num_classes)])


@pytest.mark.parametrize("seed", range(5))
def test_binned_operating_point_matches_thresholds_at_every_edge(seed):
    rng = np.random.default_rng(seed)
    labels = rng.integers(-2, 3, 400)  # -2 not evaluated, -1 negative, classes 0..2 (class 2 rare below)
    labels[labels == 2] = np.where(rng.random((labels == 2).sum()) < 0.1, 2, -1)
    logits = rng.normal(size=400) * 4 + 3 * (labels >= 0)
    scores = 1 / (1 + np.exp(-logits))
    scores[:5] = [0.0, 1.0, 0.5, 1 - 1e-9, 1e-9]  # the ends and ties with bin edges
    hist = R.score_histograms(scores, labels, 3)
    assert hist.sum() == (labels >= -1).sum()
    for precision in (0.5, 0.7, 0.9, 1.0):
        recall, per_class = R.binned_operating_point(hist, precision)
        want, want_class = brute_force_at_edges(scores, labels, 3, precision)
        assert recall == pytest.approx(want)
        np.testing.assert_allclose(per_class, want_class)


def test_bootstrap_is_paired_and_collapses_on_identical_windows():
    rng = np.random.default_rng(0)
    labels = np.where(rng.random(500) < 0.2, rng.integers(0, 2, 500), -1)  # 20% positives
    good = np.where(labels >= 0, 0.9, 0.1) + rng.normal(size=500) * 0.05
    noisy = rng.random(500)
    h_good = R.score_histograms(good, labels, 2)
    same = R.bootstrap_recall({"a": np.stack([h_good] * 4), "b": np.stack([h_good] * 4)}, ["car", "bus"], 0.7,
                              samples=200)
    assert same["methods"]["b"]["difference"] == [0.0, 0.0]  # the same resamples for both methods
    point = R.binned_operating_point(h_good * 4, 0.7)[0]
    assert same["methods"]["a"]["recall"] == pytest.approx([point, point])  # every window alike
    windows = [R.score_histograms(good[i::5], labels[i::5], 2) for i in range(5)]
    mixed = R.bootstrap_recall({"good": np.stack(windows), "noisy": np.stack(
        [R.score_histograms(noisy[i::5], labels[i::5], 2) for i in range(5)])}, ["car", "bus"], 0.7, samples=300)
    lo, hi = mixed["methods"]["noisy"]["difference"]
    assert hi < 0 and lo >= -1  # noisy scores never reach precision 0.7: recall 0 against ~1
    assert set(mixed["methods"]["good"]["classes"]) == {"car", "bus"}


def test_threshold_bad_input_names_the_argument():
    with pytest.raises(ValueError, match="'positive' has no positive"):
        R.threshold_at_precision(np.zeros(3), np.zeros(3, bool), 0.7)
    with pytest.raises(ValueError, match="'scores'"):
        R.threshold_at_precision(np.array([0.1, np.nan]), np.array([True, False]), 0.7)
    with pytest.raises(ValueError, match="'scores'"):
        R.threshold_at_precision(np.zeros(3), np.zeros(2, bool), 0.7)


# --------------------------------------------------------------------------- boxes and labels

SMALL = EvalGrid(extent=8.0, voxel=0.4, z_range=(0.0, 2.0))  # 20 x 20 x 5 cells


def test_box_cells_match_a_test_of_every_cell():
    boxes = torch.tensor([[1.0, -0.5, 0.8, 3.0, 1.2, 1.5, 0.6, 0.0],  # rotated car
                          [-2.3, 2.1, 0.9, 0.5, 0.5, 1.8, -1.2, 3.0],  # pedestrian
                          [1.5, -0.5, 0.8, 1.0, 1.0, 1.0, 0.0, 2.0],  # overlaps the car: car wins
                          [30.0, 0.0, 1.0, 4.0, 2.0, 2.0, 0.0, 1.0]])  # outside the grid
    flat, cls = R.box_cells(SMALL, boxes)
    centres = SMALL.centres(torch.arange(SMALL.cells)).double()
    expected = torch.full((SMALL.cells,), -1, dtype=torch.int64)
    for box in reversed(boxes.double().tolist()):  # the first box written last wins
        x, y, z, l, w, h, yaw, c = box
        dx, dy, dz = centres[:, 0] - x, centres[:, 1] - y, centres[:, 2] - z
        along = math.cos(yaw) * dx + math.sin(yaw) * dy
        across = -math.sin(yaw) * dx + math.cos(yaw) * dy
        inside = (along.abs() <= l / 2) & (across.abs() <= w / 2) & (dz.abs() <= h / 2)
        expected[inside] = int(c)
    assert torch.equal(flat, torch.nonzero(expected >= 0).flatten())
    assert torch.equal(cls, expected[flat])
    assert set(cls.tolist()) == {0, 2, 3}  # class 2 keeps the overlap's cells outside the car


def hand_window(with_boxes=True, sweep_times_s=(0.0, 0.6), boxes_at=(0.6,)):
    """A window dict with one ray per sweep along +x at y = 0.2, z = 0.6 from x = -3.8 to 1.0 m,
    and a 0.8 x 0.8 x 0.7 m box at (-2, 2, 0.8) m at the times ``boxes_at``."""
    n = len(sweep_times_s)
    sample = {"rays_origin": torch.tensor([[-3.8, 0.2, 0.6]] * n),
              "rays_point": torch.tensor([[1.0, 0.2, 0.6]] * n),
              "rays_time": torch.tensor(sweep_times_s, dtype=torch.float32),
              "rays_sweep": torch.arange(n), "meta": {"log_id": "hand", "timestamp_ns": 0}}
    if with_boxes:
        sample["boxes"] = torch.tensor([[-2.0, 2.0, 0.8, 0.8, 0.8, 0.7, 0.0, t, 1.0] for t in boxes_at])
    return sample


def test_window_points_label_boxes_visible_space_and_skip_unknown():
    cfg = R.RecallConfig(times=(0.6,), grid=SMALL)
    (queries, labels), = R.window_points(hand_window(), cfg, torch.device("cpu"), "hand")
    assert torch.all(queries[:, 3] == 0.6)
    positives = queries[labels >= 0]
    # The box (x in [-2.4, -1.6], y in [1.6, 2.4], z in [0.45, 1.15]) is never seen: its 2 x 2 x 2
    # cells are positives anyway, of class 1.
    assert len(positives) == 8 and torch.all(labels[labels >= 0] == 1)
    assert torch.all((positives[:, 0] > -2.4) & (positives[:, 0] < -1.6))
    # Negatives: the 13 cells the ray passes through (centres x = -3.8, -3.4, ..., 1.0 m), the
    # return's included.
    negatives = queries[labels == R.NEGATIVE]
    assert len(negatives) == 13
    assert torch.allclose(negatives[:, 1], torch.tensor(0.2)) and torch.allclose(negatives[:, 2], torch.tensor(0.6))
    assert len(queries) == 21


def test_times_without_boxes_give_negatives_only():
    cfg = R.RecallConfig(times=(0.0, 0.6), grid=SMALL)
    per_time = R.window_points(hand_window(boxes_at=(0.6,)), cfg, torch.device("cpu"), "hand")
    assert (per_time[0][1] >= 0).sum() == 0 and (per_time[1][1] >= 0).sum() == 8


def test_empty_sweep_at_an_evaluation_time_names_window_and_time():
    cfg = R.RecallConfig(times=(0.6, 1.2), grid=SMALL)
    with pytest.raises(ValueError, match=r"hand: no LiDAR return in a sweep at t = 1.2 s"):
        R.window_points(hand_window(), cfg, torch.device("cpu"), "hand")


def test_window_without_box_annotations_is_an_error():
    cfg = R.RecallConfig(times=(0.6,), grid=SMALL)
    with pytest.raises(ValueError, match="hand: the log has no box annotations"):
        R.window_points(hand_window(with_boxes=False), cfg, torch.device("cpu"), "hand")


class Windows(list):
    """A dataset of window dicts."""


def test_no_box_in_any_window_is_an_error():
    cfg = R.RecallConfig(times=(0.6,), grid=SMALL)
    data = Windows([hand_window(boxes_at=(1.8,))])
    with pytest.raises(ValueError, match="no point of the 1 evaluated windows lies in a labelled box"):
        R.evaluate_recall({"m": lambda s: lambda q: torch.zeros(len(q))}, data, [0], ["a", "b"], cfg)


def test_grid_that_does_not_fit_says_how_much_it_needs():
    grid = EvalGrid()  # 400 x 400 x 15 cells
    with pytest.raises(MemoryError, match=r"needs up to 0.\d\d GiB .*400 x 400 x 15 cells x 5 times"):
        check_memory(grid, (0.6, 1.2, 1.8, 2.4, 3.0), 28, torch.device("cpu"), available=2**20)
    assert check_memory(grid, (0.6,), 28, torch.device("cpu"), available=2**40) == 400 * 400 * 15 * 29
    with pytest.raises(MemoryError, match="GiB on cpu"):
        R.evaluate_recall({"m": None}, Windows([hand_window()]), [0], ["a", "b"],
                          R.RecallConfig(grid=EvalGrid(extent=40000.0, voxel=0.2)))


def cell_of(grid, xyz):
    """Flat cell index [N] of points [N, 3] (-1 outside the grid), exactly: the queries are cell centres, half a
    cell from every face, so the floor of (x - lower) / voxel in float64 is the cell on any CPU."""
    nx, ny, nz = grid.shape
    index = torch.floor((xyz.double() - torch.tensor(grid.lower, dtype=torch.float64)) / grid.voxel).long()
    ix, iy, iz = index.unbind(1)
    inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny) & (iz >= 0) & (iz < nz)
    return torch.where(inside, (iz * ny + iy) * nx + ix, -1)


def test_evaluate_recall_oracle_and_inverse_predictors():
    cfg = R.RecallConfig(times=(0.0, 0.6), grid=SMALL)
    data = Windows([hand_window(boxes_at=(0.0, 0.6)), hand_window(boxes_at=(0.6,))])

    def oracle(sample):
        flat, _ = R.box_cells(SMALL, sample["boxes"][:, [0, 1, 2, 3, 4, 5, 6, 8]])
        return lambda q: torch.isin(cell_of(SMALL, q[:, :3]), flat).float()

    results = R.evaluate_recall({"oracle": oracle, "inverse": lambda s: (lambda q: 1 - oracle(s)(q))},
                                data, [0, 1], ["car", "pedestrian"], cfg)
    assert results["points"] == {"positives": 24, "negatives": 52}
    m = results["methods"]["oracle"]
    assert m["reached"] and m["threshold"] == 1.0 and m["recall"] == 1.0
    assert m["classes"] == {"pedestrian": {"recall": 1.0, "positives": 24}}
    inv = results["methods"]["inverse"]
    assert not inv["reached"] and inv["precision"] == pytest.approx(24 / 76)
    md = R.format_table(results)
    assert "not reached (best precision 0.316)" in md
    assert "| oracle | 1.0000 | 1.000 | 1.000 | [1.000, 1.000] | - | 1.000 |" in md
    assert "| inverse | not reached (best precision 0.316) | - | 0 | [0.000, 0.000] | [-1.000, -1.000] |" in md
    assert results["bootstrap"]["windows"] == 2 and results["bootstrap"]["reference"] == "oracle"


def test_sweep_times_are_the_earliest_emission():
    sample = {"rays_sweep": torch.tensor([0, 0, 1, 1, 2]),
              "rays_time": torch.tensor([0.05, 0.0, 0.62, 0.6, 1.2])}
    assert torch.allclose(sweep_times(sample), torch.tensor([0.0, 0.6, 1.2], dtype=torch.float64))


@cuda_only
def test_window_points_on_the_gpu_match_the_cpu():
    cfg = R.RecallConfig(times=(0.0, 0.6), grid=SMALL)
    sample = hand_window(boxes_at=(0.0, 0.6))
    gen = torch.Generator().manual_seed(0)
    n = 2000  # random rays from near the grid's centre, so many cells are seen
    sample["rays_origin"] = torch.cat([sample["rays_origin"], 0.5 * torch.randn(n, 3, generator=gen)])
    sample["rays_point"] = torch.cat([sample["rays_point"], 5 * torch.randn(n, 3, generator=gen)])
    sample["rays_time"] = torch.cat([sample["rays_time"], 0.6 * (torch.arange(n) % 2).float()])
    sample["rays_sweep"] = torch.cat([sample["rays_sweep"], torch.arange(n) % 2])
    for (q_cpu, y_cpu), (q_gpu, y_gpu) in zip(R.window_points(sample, cfg, torch.device("cpu"), "w"),
                                              R.window_points(sample, cfg, torch.device("cuda"), "w")):
        assert torch.equal(q_cpu, q_gpu.cpu()) and torch.equal(y_cpu, y_gpu.cpu())
        assert (y_cpu == R.NEGATIVE).sum() > 100
