"""The demo's held-out score: average precision, the persistence baseline, the evaluation loop."""

import numpy as np
import pytest
import torch

from uno.eval.occupancy import (OccupancyEvalConfig, average_precision, evaluate, format_results,
                                persistence_scores)


def _ap_by_thresholds(scores, labels):
    """AP from its definition: over distinct thresholds high to low, (R_k - R_{k-1}) * P_k."""
    ap, prev_recall = 0.0, 0.0
    for tau in sorted(set(scores.tolist()), reverse=True):
        predicted = scores >= tau
        tp = np.sum(predicted & labels)
        recall, precision = tp / labels.sum(), tp / predicted.sum()
        ap += (recall - prev_recall) * precision
        prev_recall = recall
    return ap


def test_average_precision_by_hand():
    assert average_precision(np.array([0.9, 0.8, 0.7, 0.6]), np.array([1, 0, 1, 0], bool)) == \
        pytest.approx(0.5 * 1 + 0.5 * 2 / 3)
    # a 0/1 predictor: one operating point (P = 1/2 at R = 1/2), then everything (P = 1/2 at R = 1)
    assert average_precision(np.array([1.0, 1, 0, 0]), np.array([1, 0, 1, 0], bool)) == pytest.approx(0.5)
    assert np.isnan(average_precision(np.array([0.3, 0.2]), np.zeros(2, bool)))
    with pytest.raises(ValueError, match="'scores'"):
        average_precision(np.zeros(3), np.zeros(2, bool))


def test_average_precision_matches_its_definition_with_ties(gen):
    scores = (torch.rand(500, generator=gen) * 20).floor().numpy() / 20  # many ties
    labels = (torch.rand(500, generator=gen) < 0.3).numpy()
    assert average_precision(scores, labels) == pytest.approx(_ap_by_thresholds(scores, labels), rel=1e-12)


def test_persistence_marks_voxels_of_the_newest_sweep_only():
    cfg = OccupancyEvalConfig(voxel=0.5, current_sweep_after=-0.05)
    points = torch.tensor([[1.1, 2.2, 0.1, 0.0], [-0.2, -0.3, -1.2, 0.0],  # newest sweep
                           [5.0, 5.0, 0.0, -0.3]])                          # older sweep
    queries = torch.tensor([[1.4, 2.01, 0.4, 0.0],   # same voxel as point 0
                            [1.4, 2.01, 0.4, 3.0],   # same place later: persistence says the same
                            [1.6, 2.2, 0.1, 0.0],    # next voxel in x
                            [-0.01, -0.49, -1.01, 1.0],  # same voxel as point 1 (negative indices)
                            [5.1, 5.1, 0.1, 0.0]])   # an old sweep's voxel: not the last sweep
    assert persistence_scores(points, queries, cfg).tolist() == [1.0, 1.0, 0.0, 1.0, 0.0]


class _Disc:
    """A world with one disc moving along +x at 2 m/s (radius 1 m), oracle and moving mask exact."""

    def __len__(self):
        return 2

    def _inside(self, q):
        return ((q[:, 0] - 2.0 * q[:, 3]) ** 2 + q[:, 1] ** 2 < 1.0) & (q[:, 2].abs() < 1.0)

    def occupancy(self, index, q):
        return self._inside(q)

    moving_mask = occupancy

    def __getitem__(self, index):
        """History: a ring on the disc's rim at t = 0. Rays: from (3, -6, 0) across the disc's path to
        targets on y = 4, emitted during each evaluation sweep."""
        g = torch.Generator().manual_seed(index)
        angles = torch.rand(300, generator=g) * 2 * torch.pi
        ring = torch.stack([angles.cos(), angles.sin(), torch.rand(300, generator=g) - 0.5,
                            torch.zeros(300)], 1)
        n = 4000
        targets = torch.stack([torch.rand(n, generator=g) * 14 - 4, torch.full((n,), 4.0),
                               torch.rand(n, generator=g) - 0.5], 1)
        times = torch.randint(0, 4, (n,), generator=g).float() + 0.1 * torch.rand(n, generator=g)
        return {"points": ring, "rays_origin": torch.tensor([3.0, -6.0, 0.0]).expand(n, 3),
                "rays_point": targets, "rays_time": times}


class _Forecaster(torch.nn.Module):
    """Knows the motion: logit high inside the disc's position at the query's time."""

    def encode(self, points, points_batch, batch_size):
        return torch.zeros(batch_size, 1, 1, 1)

    def decode(self, z, queries):
        q = queries[0]
        d = ((q[:, 0] - 2.0 * q[:, 3]) ** 2 + q[:, 1] ** 2).sqrt()
        return (5.0 * (1.0 - d) - 2 * (q[:, 2].abs() > 1.0).float())[None]


def test_evaluate_scores_a_forecaster_above_persistence_on_the_moving_disc():
    cfg = OccupancyEvalConfig(queries_per_time=3000, voxel=0.5)
    results = evaluate(_Forecaster(), _Disc(), [0, 1], ((-4.0, 10.0), (-8.0, 8.0)), cfg)
    model, persistence = results["model"], results["persistence"]
    assert model["moving"]["ap"] > 0.95
    assert persistence["moving"]["ap_at"][3.0] < 0.5  # the disc has left its last-seen place
    assert persistence["moving"]["ap"] < model["moving"]["ap"]
    assert persistence["moving"]["ap_forecast"] < 0.5 < 0.95 < model["moving"]["ap_forecast"]
    assert model["all"]["queries"] == 2 * 4 * 3000
    assert 0 < model["moving"]["occupied"] < 1
    table = format_results(results)
    assert "persistence" in table and "moving" in table


def test_bev_maps_put_rows_along_y_and_columns_along_x(tmp_path):
    from uno.viz.forecast import bev_queries, forecast_maps, plot_forecast

    roi = ((0.0, 4.0), (-1.0, 1.0))
    q, (rows, cols) = bev_queries(roi, 0.5, heights=(0.0, 1.0), t=2.0)
    assert (rows, cols) == (4, 8) and q.shape == (4 * 8 * 2, 4)
    assert q[0].tolist() == [0.25, -0.75, 0.0, 2.0] and q[1].tolist() == [0.25, -0.75, 1.0, 2.0]
    assert q[2].tolist() == [0.75, -0.75, 0.0, 2.0]  # next column: x grows

    def oracle(q):  # occupied for x > 3 m at height 1 m only; the map keeps the max over heights
        return (q[:, 0] > 3.0) & (q[:, 2] == 1.0)

    predicted, truth = forecast_maps(lambda q: torch.full((len(q),), 0.25), oracle, roi, 0.5, (0.0, 1.0),
                                     (0.0, 1.0))
    assert predicted.shape == truth.shape == (2, 4, 8)
    assert truth[:, :, 6:].eq(1).all() and truth[:, :, :6].eq(0).all()
    assert predicted.eq(0.25).all()
    points = torch.cat([torch.rand(50, 3), -torch.rand(50, 1).round()], 1)
    plot_forecast(tmp_path / "f.png", points, predicted, truth, roi, (0.0, 1.0), title="test")
    assert (tmp_path / "f.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_queries_lie_on_the_rays_of_each_evaluation_sweep():
    from uno.eval.occupancy import draw_queries

    world, cfg = _Disc(), OccupancyEvalConfig(queries_per_time=500, behind_return=1.0)
    sample = world[0]
    drawn = draw_queries(world, 0, sample, ((-4.0, 10.0), (-8.0, 8.0)), cfg, torch.Generator().manual_seed(0))
    q = drawn["queries"]
    assert q.shape == (4 * 500, 4)
    buckets = q[:, 3].floor()
    assert torch.equal(torch.bincount(buckets.long()), torch.full((4,), 500))
    assert ((q[:, 3] - buckets) < 0.1).all()
    # Each query is on the line from the sensor to some return, at most 1 m past it.
    origin = sample["rays_origin"][0]
    to_query = q[:, :3] - origin
    to_targets = sample["rays_point"] - origin
    cos = (to_query / to_query.norm(dim=1, keepdim=True)) @ (to_targets / to_targets.norm(dim=1, keepdim=True)).T
    best = cos.argmax(1)
    assert (cos.max(1).values > 1 - 1e-5).all()
    assert (to_query.norm(dim=1) <= to_targets[best].norm(dim=1) + 1.0 + 1e-4).all()
    assert torch.equal(drawn["occupied"], world.occupancy(0, q))
    assert drawn["subset"]["moving"].any() and not drawn["subset"]["moving"].all()
