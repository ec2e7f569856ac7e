"""CD / NFCD / L1 / AbsRel: hand-checked cases, random clouds against brute force, and the two modes."""

import math

import pytest
import torch

from uno.eval import pointcloud_metrics as pm


def brute_nearest_sq(a, b):
    """[N] squared distance from each row of a to its nearest row of b, by the full distance matrix."""
    return ((a.double()[:, None, :] - b.double()[None, :, :]) ** 2).sum(-1).min(dim=1).values


def brute_cd(gt, pred):
    return 0.5 * float(brute_nearest_sq(gt, pred).mean()) + 0.5 * float(brute_nearest_sq(pred, gt).mean())


def random_cloud(gen, n, scale=30.0):
    return (torch.rand(n, 3, generator=gen, dtype=torch.float64) - 0.5) * 2 * scale


def random_unit(gen, n):
    v = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    return v / v.norm(dim=1, keepdim=True)


def test_chamfer_hand_checked():
    gt = torch.tensor([[0.0, 0.0, 0.0]])
    pred = torch.tensor([[1.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    # GT -> pred: 1; pred -> GT: (1 + 9) / 2 = 5; CD = (1 + 5) / 2.
    assert pm.chamfer_distance(gt, pred) == pytest.approx(3.0)
    assert pm.chamfer_distance(gt, pred, backend="tiled") == pytest.approx(3.0)


@pytest.mark.parametrize("backend", ["kdtree", "tiled"])
def test_chamfer_random_matches_brute_force(gen, backend):
    gt, pred = random_cloud(gen, 700), random_cloud(gen, 450)
    assert pm.chamfer_distance(gt, pred, backend=backend) == pytest.approx(brute_cd(gt, pred), rel=1e-9)


def test_tiled_nearest_matches_kdtree_with_many_tiles(gen):
    query, ref = random_cloud(gen, 333), random_cloud(gen, 257)
    sq_k, idx_k = pm.nearest_neighbors(query, ref, backend="kdtree")
    # 100 elements per tile: ref split into tiles of 100, one query row per tile.
    sq_t, idx_t = pm.nearest_neighbors(query, ref, backend="tiled", tile_elements=100)
    torch.testing.assert_close(sq_t, sq_k, rtol=1e-9, atol=1e-9)
    assert torch.equal(idx_t, idx_k)
    torch.testing.assert_close(sq_k, brute_nearest_sq(query, ref), rtol=1e-9, atol=1e-9)


def test_metrics_on_device_match_cpu(device, gen):
    gt, pred = random_cloud(gen, 500).float(), random_cloud(gen, 400).float()
    expected = brute_cd(gt, pred)
    assert pm.chamfer_distance(gt.to(device), pred.to(device)) == pytest.approx(expected, rel=1e-5)


def test_near_field_chamfer_hand_checked():
    gt = torch.tensor([[1.0, 0.0, 0.0], [80.0, 0.0, 0.0]])
    pred = torch.tensor([[3.0, 0.0, 0.0], [0.0, 0.0, 5.0]])
    # Only (1,0,0) and (3,0,0) are in the near field (z = 5 > 4.5 and x = 80 > 70 are out): CD = (4 + 4) / 2.
    assert pm.near_field_chamfer_distance(gt, pred) == pytest.approx(4.0)
    # Full CD: GT -> pred: (4 + 77^2) / 2; pred -> GT: (4 + 1 + 25) / 2.
    assert pm.chamfer_distance(gt, pred) == pytest.approx(0.5 * (4 + 77 ** 2) / 2 + 0.5 * (4 + 26) / 2)


def test_near_field_chamfer_is_zero_without_near_points():
    gt = torch.tensor([[1.0, 0.0, 0.0]])
    pred = torch.tensor([[100.0, 0.0, 0.0]])
    assert pm.near_field_chamfer_distance(gt, pred) == 0.0


def test_near_field_random_matches_brute_force(gen):
    gt, pred = random_cloud(gen, 600, scale=100.0), random_cloud(gen, 500, scale=100.0)
    box = torch.tensor(pm.NEAR_FIELD, dtype=torch.float64)

    def inside(p):
        return p[((p >= box[:3]) & (p <= box[3:])).all(dim=1)]

    assert pm.near_field_chamfer_distance(gt, pred) == pytest.approx(brute_cd(inside(gt), inside(pred)), rel=1e-9)


def test_box_exit_distance_hand_checked():
    origins = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [10.0, 0.0, 0.0],
                            [0.0, 0.0, 0.0]])
    s = 1 / math.sqrt(2)
    dirs = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [s, s, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    exit_d = pm.box_exit_distance(origins, dirs)
    torch.testing.assert_close(exit_d, torch.tensor([70.0, 4.5, 70.0 * math.sqrt(2), 80.0, 70.0]))


def test_depth_errors_hand_checked():
    l1, absrel = pm.depth_errors(torch.tensor([2.0, 4.0]), torch.tensor([1.0, 5.0]))
    assert l1 == pytest.approx(1.0)
    assert absrel == pytest.approx((0.5 + 0.25) / 2)


def test_evalkit_hand_checked():
    origins = torch.zeros(2, 3)
    dirs = torch.tensor([[2.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # not unit: normalised by the metric
    m = pm.frame_metrics_evalkit(origins, dirs, torch.tensor([10.0, 20.0]), torch.tensor([12.0, 20.0]))
    assert m["L1"] == pytest.approx(1.0)
    assert m["AbsRel"] == pytest.approx(0.1)
    # GT (10,0,0), (0,20,0); pred (12,0,0), (0,20,0): each direction's mean nearest squared distance is 2.
    assert m["CD"] == pytest.approx(2.0)
    assert m["NFCD"] == pytest.approx(2.0)


def test_4docc_clamps_depths_to_the_near_field():
    origin = torch.zeros(3)
    gt = torch.tensor([[100.0, 0.0, 0.0], [0.0, 10.0, 0.0]])
    pred = torch.tensor([[80.0, 0.0, 0.0], [0.0, 12.0, 0.0]])
    m = pm.frame_metrics_4docc(origin, gt, pred)
    # Along +x both depths clamp to 70 (error 0); along +y the error is 2 of 10.
    assert m["L1"] == pytest.approx(1.0)
    assert m["AbsRel"] == pytest.approx(0.1)
    unclamped = pm.frame_metrics_evalkit(torch.zeros(2, 3), gt, torch.tensor([100.0, 10.0]),
                                         torch.tensor([80.0, 12.0]))
    assert unclamped["L1"] == pytest.approx(11.0)


def test_4docc_random_matches_brute_force(gen):
    origin = torch.zeros(3, dtype=torch.float64)
    gt = random_unit(gen, 300) * (1 + 120 * torch.rand(300, 1, generator=gen, dtype=torch.float64))
    pred = random_unit(gen, 500) * (1 + 120 * torch.rand(500, 1, generator=gen, dtype=torch.float64))
    m = pm.frame_metrics_4docc(origin, gt, pred)

    gt_u = gt / gt.norm(dim=1, keepdim=True)
    pred_u = pred / pred.norm(dim=1, keepdim=True)
    match = torch.cdist(gt_u, pred_u).argmin(dim=1)
    # With the origin at the box centre in x, y, a ray leaves where its largest scaled coordinate hits 1.
    half = torch.tensor([70.0, 70.0, 4.5], dtype=torch.float64)
    exit_d = 1 / (gt_u.abs() / half).max(dim=1).values
    d_gt = torch.minimum(gt.norm(dim=1), exit_d)
    d_pred = torch.minimum(pred.norm(dim=1)[match], exit_d)
    assert m["L1"] == pytest.approx(float((d_gt - d_pred).abs().mean()), rel=1e-9)
    assert m["AbsRel"] == pytest.approx(float(((d_gt - d_pred).abs() / d_gt).mean()), rel=1e-9)
    assert m["CD"] == pytest.approx(brute_cd(gt, pred), rel=1e-9)


def test_modes_agree_for_one_to_one_rays(gen):
    """Predictions along the GT rays from one origin inside the near field: both modes give the same."""
    n = 400
    origin = torch.tensor([1.5, -2.0, 1.8], dtype=torch.float64)
    unit = random_unit(gen, n)
    exit_d = pm.box_exit_distance(origin.expand(n, 3), unit)
    gt_depth = exit_d * (0.05 + 0.9 * torch.rand(n, generator=gen, dtype=torch.float64))
    pred_depth = exit_d * (0.05 + 0.9 * torch.rand(n, generator=gen, dtype=torch.float64))
    kit = pm.frame_metrics_evalkit(origin.expand(n, 3), unit, gt_depth, pred_depth)
    perm = torch.randperm(n, generator=gen)  # 4d-occ needs no ray order
    occ = pm.frame_metrics_4docc(origin, origin + unit * gt_depth[:, None],
                                 (origin + unit * pred_depth[:, None])[perm])
    for k in pm.METRICS:
        assert occ[k] == pytest.approx(kit[k], rel=1e-9), k


def test_bad_inputs_name_the_argument():
    pts = torch.rand(4, 3)
    with pytest.raises(ValueError, match="'gt'.*at least one point"):
        pm.chamfer_distance(torch.zeros(0, 3), pts)
    with pytest.raises(ValueError, match=r"'pred'.*\[N, 3\]"):
        pm.chamfer_distance(pts, torch.rand(4, 2))
    with pytest.raises(ValueError, match="'pred'.*finite"):
        pm.chamfer_distance(pts, torch.tensor([[float("nan"), 0.0, 0.0]]))
    with pytest.raises(ValueError, match="'gt_depth'.*positive"):
        pm.depth_errors(torch.tensor([0.0, 1.0]), torch.tensor([1.0, 1.0]))
    with pytest.raises(ValueError, match="'pred_depth'.*shape"):
        pm.depth_errors(torch.tensor([1.0, 1.0]), torch.tensor([1.0]))
    with pytest.raises(ValueError, match="'directions'.*zero length"):
        pm.frame_metrics_evalkit(torch.zeros(2, 3), torch.zeros(2, 3), torch.ones(2), torch.ones(2))
    with pytest.raises(ValueError, match="'origin'"):
        pm.frame_metrics_4docc(torch.zeros(2), pts + 1, pts + 1)
    with pytest.raises(ValueError, match="'backend'"):
        pm.nearest_neighbors(pts, pts, backend="faiss")


def test_accumulator_per_horizon_and_average():
    acc = pm.MetricAccumulator()
    acc.add("0.6s", {"NFCD": 1.0, "CD": 2.0, "AbsRel": 0.1, "L1": 1.0})
    acc.add("0.6s", {"NFCD": 3.0, "CD": 4.0, "AbsRel": 0.3, "L1": 3.0})
    acc.add("1.2s", {"NFCD": 5.0, "CD": 9.0, "AbsRel": 0.5, "L1": 8.0})
    s = acc.summary()
    assert s["per_horizon"]["0.6s"] == pytest.approx({"NFCD": 2.0, "CD": 3.0, "AbsRel": 0.2, "L1": 2.0,
                                                      "frames": 2})
    assert s["per_horizon"]["1.2s"]["CD"] == pytest.approx(9.0)
    # Averaged over frames, not over horizons.
    assert s["average"] == pytest.approx({"NFCD": 3.0, "CD": 5.0, "AbsRel": 0.3, "L1": 4.0, "frames": 3})
    with pytest.raises(ValueError, match="no frame"):
        pm.MetricAccumulator().summary()
