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


def occ(origins, dirs, gt, pred):
    f64 = torch.float64
    return pm.frame_metrics_4docc(torch.tensor(origins, dtype=f64), torch.tensor(dirs, dtype=f64),
                                  torch.tensor(gt, dtype=f64), torch.tensor(pred, dtype=f64))


def test_4docc_pairs_each_prediction_with_its_own_ray_and_origin():
    """Two rays of one sweep from origins 4 m apart (the sensor moved): each prediction is 1 m long on its
    own ray. Re-matching by direction from the mean origin would pair them crosswise."""
    m = occ([[-2.0, 0, 0], [2.0, 0, 0]], [[0.0, 1, 0], [0.0, 1, 0]], [10.0, 30.0], [11.0, 31.0])
    assert m["L1"] == pytest.approx(1.0)
    assert m["AbsRel"] == pytest.approx((1 / 10 + 1 / 30) / 2)
    assert m["rays"] == 2


def test_4docc_clamps_depths_to_the_near_field():
    gt = [100.0, 10.0]
    m = occ([[0.0, 0, 0]] * 2, [[1.0, 0, 0], [0.0, 1, 0]], gt, [80.0, 12.0])
    # Along +x both depths clamp to 70 (error 0); along +y the error is 2 of 10.
    assert m["L1"] == pytest.approx(1.0)
    assert m["AbsRel"] == pytest.approx(0.1)
    unclamped = pm.frame_metrics_evalkit(torch.zeros(2, 3), torch.tensor([[1.0, 0, 0], [0.0, 1, 0]]),
                                         torch.tensor(gt), torch.tensor([80.0, 12.0]))
    assert unclamped["L1"] == pytest.approx(11.0)


def test_4docc_clamp_tolerance_is_two_centimetres():
    # A return 1 cm past x = 70 is inside the widened box: it stays at 70.01 (error 1.01 against 69).
    assert occ([[0.0, 0, 0]], [[1.0, 0, 0]], [70.01], [69.0])["L1"] == pytest.approx(1.01)
    # 3 cm past it, it moves back to the plane: error 1.0.
    assert occ([[0.0, 0, 0]], [[1.0, 0, 0]], [70.03], [69.0])["L1"] == pytest.approx(1.0)
    # A diagonal ray leaves x = 70 at y = 69.99, then meets y = 70 at x = 70.01, still within the tolerance:
    # walking back from the return, the reference stops at that second plane, 70.01 * sqrt(2) from the origin.
    s = 1 / math.sqrt(2)
    m = occ([[0.0, -0.01, 0]], [[s, s, 0]], [100.0], [50.0])
    assert m["L1"] == pytest.approx(70.01 * math.sqrt(2) - 50.0)
    assert m["AbsRel"] == pytest.approx((70.01 * math.sqrt(2) - 50.0) / (70.01 * math.sqrt(2)))


def test_4docc_drops_returns_within_one_centimetre_of_the_sensor():
    m = occ([[0.0, 0, 0]] * 2, [[1.0, 0, 0], [0.0, 1, 0]], [0.005, 10.0], [3.0, 11.0])
    assert m["rays"] == 1 and m["L1"] == pytest.approx(1.0)
    assert occ([[0.0, 0, 0]], [[1.0, 0, 0]], [0.01], [3.0]) is None  # nothing left to score


def test_4docc_origin_outside_the_box_enters_it_along_the_ray():
    # From x = 80 looking back (-x): the ray enters the box at x = 70, 10 m along it. A return at x = 75 lies
    # before the entry: it moves to the entry, its clamped length is 0, so it adds no error but is counted.
    # A return at x = 60 is inside the box and keeps its full 20 m from the origin: error 5, AbsRel 5 / 20.
    m = occ([[80.0, 0, 0]] * 2, [[-1.0, 0, 0]] * 2, [5.0, 20.0], [7.0, 25.0])
    assert m["rays"] == 2
    assert m["L1"] == pytest.approx(5.0 / 2)
    assert m["AbsRel"] == pytest.approx(0.25 / 2)
    # From x = -80 along +x, the return at x = 120 clamps to x = 70 (150 m), the entry at x = -70 (10 m):
    # clamped length 140; the prediction at x = 20 (100 m) errs by 50.
    m = occ([[-80.0, 0, 0]], [[1.0, 0, 0]], [200.0], [100.0])
    assert m["L1"] == pytest.approx(50.0) and m["AbsRel"] == pytest.approx(50.0 / 140.0)
    # A ray above the box (z = 10) never enters it: counted, no error; the other ray scores 1 m.
    m = occ([[0.0, 0, 10.0], [0.0, 0, 0]], [[1.0, 0, 0], [1.0, 0, 0]], [30.0, 10.0], [20.0, 11.0])
    assert m["rays"] == 2 and m["L1"] == pytest.approx(0.5)


def test_4docc_free_cloud_matches_by_the_reference_angles(gen):
    """A free cloud: each GT point takes the range of the predicted point nearest in (atan2(x, y),
    atan2(z, y)) from the sweep origin; the clamp as above (here: a brute-force re-implementation)."""
    origin = torch.tensor([1.0, -2.0, 1.5], dtype=torch.float64)
    gt = origin + random_unit(gen, 300) * (0.5 + 120 * torch.rand(300, 1, generator=gen, dtype=torch.float64))
    pred = origin + random_unit(gen, 500) * (0.5 + 120 * torch.rand(500, 1, generator=gen, dtype=torch.float64))
    m = pm.frame_metrics_4docc_points(origin, gt, pred)

    def angles(v):
        return torch.stack([torch.atan2(v[:, 0], v[:, 1]), torch.atan2(v[:, 2], v[:, 1])], 1)

    gv, pv = gt - origin, pred - origin
    # Direct differences, not cdist's matrix-product path (|a|^2 + |b|^2 - 2ab cancels), which could pick
    # another of two near neighbours than an exact search does.
    match = torch.cdist(angles(gv), angles(pv), compute_mode="donot_use_mm_for_euclid_dist").argmin(dim=1)
    gt_u = gv / gv.norm(dim=1, keepdim=True)
    lo = torch.tensor(pm.NEAR_FIELD[:3], dtype=torch.float64)
    hi = torch.tensor(pm.NEAR_FIELD[3:], dtype=torch.float64)

    def near(p):
        return bool(((p >= lo - 0.02) & (p <= hi + 0.02)).all())

    def clamp(d):
        """Ray by ray, as the reference: a return more than 2 cm outside the box walks back along its ray to
        the first of the six planes whose crossing lies within 2 cm of the box (the origin is inside it)."""
        out = d.clone()
        for i in range(d.shape[0]):
            p = origin + gt_u[i] * d[i]
            if near(p):
                continue
            back = sorted(float((plane - p[a]) / -gt_u[i, a]) for a in range(3) for plane in (lo[a], hi[a]))
            out[i] = d[i] - next(s for s in back if s >= -1e-4 and near(p - s * gt_u[i]))
        return out

    d_gt = clamp(gv.norm(dim=1))
    d_pred = clamp(pv.norm(dim=1)[match])
    assert m["L1"] == pytest.approx(float((d_gt - d_pred).abs().mean()), rel=1e-6)
    assert m["AbsRel"] == pytest.approx(float(((d_gt - d_pred).abs() / d_gt).mean()), rel=1e-6)
    assert m["CD"] == pytest.approx(brute_cd(gt, pred), rel=1e-9)


def test_modes_agree_for_one_to_one_rays(gen):
    """Predictions along the GT rays from one origin, all inside the near field: evalkit, paired 4d-occ and
    the free-cloud 4d-occ (any order) give the same numbers."""
    n = 400
    origin = torch.tensor([1.5, -2.0, 0.5], dtype=torch.float64)
    angle = 2 * math.pi * torch.rand(n, generator=gen, dtype=torch.float64)
    unit = torch.stack([angle.cos(), angle.sin(), 0.01 * torch.randn(n, generator=gen, dtype=torch.float64)], 1)
    unit /= unit.norm(dim=1, keepdim=True)
    gt_depth = 1 + 60 * torch.rand(n, generator=gen, dtype=torch.float64)
    pred_depth = 1 + 60 * torch.rand(n, generator=gen, dtype=torch.float64)
    for d in (gt_depth, pred_depth):
        assert pm.in_box(origin + unit * d[:, None]).all()  # no clamp: the modes differ only there
    kit = pm.frame_metrics_evalkit(origin.expand(n, 3), unit, gt_depth, pred_depth)
    paired = pm.frame_metrics_4docc(origin.expand(n, 3), unit, gt_depth, pred_depth)
    perm = torch.randperm(n, generator=gen)
    free = pm.frame_metrics_4docc_points(origin, origin + unit * gt_depth[:, None],
                                         (origin + unit * pred_depth[:, None])[perm])
    for k in pm.METRICS:
        assert paired[k] == pytest.approx(kit[k], rel=1e-9), k
        assert free[k] == pytest.approx(kit[k], rel=1e-9), k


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
        pm.frame_metrics_4docc_points(torch.zeros(2), pts + 1, pts + 1)
    with pytest.raises(ValueError, match="'pred_depth'.*>= 0"):
        pm.frame_metrics_4docc(pts, pts + 1, torch.ones(4), -torch.ones(4))
    with pytest.raises(ValueError, match="'backend'"):
        pm.nearest_neighbors(pts, pts, backend="faiss")


def test_accumulator_per_horizon_and_average():
    acc = pm.MetricAccumulator()
    acc.add("0.6s", {"NFCD": 1.0, "CD": 2.0, "AbsRel": 0.1, "L1": 1.0})
    acc.add("0.6s", {"NFCD": 3.0, "CD": 4.0, "AbsRel": 0.3, "L1": 3.0})
    acc.add("1.2s", {"NFCD": 5.0, "CD": 9.0, "AbsRel": 0.5, "L1": 8.0})
    acc.add("1.2s", None)  # a frame with no scored ray: reported, not averaged
    acc.add("1.8s", None)
    s = acc.summary()
    assert s["per_horizon"]["0.6s"] == pytest.approx({"NFCD": 2.0, "CD": 3.0, "AbsRel": 0.2, "L1": 2.0,
                                                      "frames": 2, "empty": 0})
    assert s["per_horizon"]["1.2s"]["CD"] == pytest.approx(9.0) and s["per_horizon"]["1.2s"]["empty"] == 1
    assert s["per_horizon"]["1.8s"] == {"NFCD": None, "CD": None, "AbsRel": None, "L1": None, "frames": 0,
                                        "empty": 1}
    # Averaged over frames, not over horizons.
    assert s["average"] == pytest.approx({"NFCD": 3.0, "CD": 5.0, "AbsRel": 0.3, "L1": 4.0, "frames": 3,
                                          "empty": 2})
    with pytest.raises(ValueError, match="no frame"):
        pm.MetricAccumulator().summary()


def test_4docc_ray_errors_on_device_match_cpu(device, gen):
    """Origins inside and outside the box, returns inside, beyond and before it: the same on every device."""
    n = 500
    origins = (torch.rand(n, 3, generator=gen, dtype=torch.float64) - 0.5) * torch.tensor([180.0, 180.0, 12.0],
                                                                                          dtype=torch.float64)
    unit = random_unit(gen, n)
    gt = 0.005 + 150 * torch.rand(n, generator=gen, dtype=torch.float64)
    pred = 150 * torch.rand(n, generator=gen, dtype=torch.float64)
    cpu = pm.ray_errors_4docc(origins, unit, gt, pred)
    dev = pm.ray_errors_4docc(origins.to(device), unit.to(device), gt.to(device), pred.to(device))
    assert dev == pytest.approx(cpu, rel=1e-9)
    start, end, hits = pm.clamp_rays(origins, unit, gt)
    assert (~hits).any() and (start > 0).any() and (end < gt).any()  # every rule is exercised


def reference_ray_errors(origins, units, gt, pred):
    """4D-Occ's L1 / AbsRel rules ray by ray, written as loops over the six planes (an independent
    re-implementation for the test): 1 cm filter, clamp with 2 cm tolerance, entry from outside."""
    lo = [float(v) for v in pm.NEAR_FIELD[:3]]
    hi = [float(v) for v in pm.NEAR_FIELD[3:]]

    def inside(p, tol):
        return all(lo[a] - tol <= p[a] <= hi[a] + tol for a in range(3))

    def crossing(start, step):  # smallest s >= -1e-4 where start + s * step lies on a plane, within 2 cm
        best = math.inf
        for a in range(3):
            for plane in (lo[a], hi[a]):
                s = 1e8 if abs(step[a]) <= 1e-8 else (plane - start[a]) / step[a]
                p = [start[b] + s * step[b] for b in range(3)]
                if s + 1e-4 >= 0 and inside(p, 0.02):
                    best = min(best, s)
        return best

    def clamp(o, u, d):  # (start, end, hits) along the ray
        p = [o[a] + d * u[a] for a in range(3)]
        if inside(p, 0.0):
            return 0.0, d, True
        start = 0.0
        if not inside(o, 0.02):
            start = crossing(o, u)
            if math.isinf(start):
                return None, None, False
            d = max(d, start)
        q = [o[a] + d * u[a] for a in range(3)]
        if not inside(q, 0.02):
            d -= crossing(q, [-c for c in u])
        return start, d, True

    l1 = absrel = 0.0
    count = 0
    for o, u, g, e in zip(origins.tolist(), units.tolist(), gt.tolist(), pred.tolist()):
        if g <= 0.01:
            continue
        count += 1
        start, end, hits = clamp(o, u, g)
        if not hits or end - start <= 0.01:
            continue
        err = abs(end - clamp(o, u, e)[1])
        l1, absrel = l1 + err, absrel + err / (end - start)
    return l1 / count, absrel / count


def test_4docc_ray_errors_match_a_loop_over_the_planes(gen):
    n = 400
    origins = (torch.rand(n, 3, generator=gen, dtype=torch.float64) - 0.5) * torch.tensor([180.0, 180.0, 12.0],
                                                                                          dtype=torch.float64)
    unit = random_unit(gen, n)
    gt = 0.005 + 150 * torch.rand(n, generator=gen, dtype=torch.float64)
    pred = 150 * torch.rand(n, generator=gen, dtype=torch.float64)
    m = pm.ray_errors_4docc(origins, unit, gt, pred)
    l1, absrel = reference_ray_errors(origins, unit, gt, pred)
    assert m["L1"] == pytest.approx(l1, rel=1e-9) and m["AbsRel"] == pytest.approx(absrel, rel=1e-9)
