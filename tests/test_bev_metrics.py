"""mAP and Soft-IoU against a direct threshold sweep in exact fractions written here, on random scores,
ties, threshold-valued scores and degenerate cases; per-class and per-time pooling."""

from fractions import Fraction

import numpy as np
import pytest
import torch

from uno.eval.bev_metrics import BevMetrics, average_precision, fmt, histograms, paired_bootstrap, soft_iou


def sweep_ap(scores, labels):
    """AP by a direct sweep over tau_k = k/100 (the float64 nearest), in exact fractions, or None."""
    scores = [Fraction(float(s)) for s in scores]
    labels = [bool(y) for y in labels]
    positives = sum(labels)
    if positives == 0:
        return None
    points = []
    for k in range(101):
        tau = Fraction(k / 100)
        tp = sum(1 for s, y in zip(scores, labels) if y and s >= tau)
        fp = sum(1 for s, y in zip(scores, labels) if not y and s >= tau)
        points.append((Fraction(tp, positives), Fraction(tp, tp + fp) if tp + fp else Fraction(1)))
    points.append((Fraction(0), Fraction(1)))
    return float(sum((points[k][0] - points[k + 1][0]) * points[k][1] for k in range(101)))


def ap_of(scores, labels):
    h = histograms(torch.as_tensor(scores, dtype=torch.float64), torch.as_tensor(labels))
    return average_precision(h[0], h[1])


@pytest.mark.parametrize("case", ["random", "ties", "on_thresholds", "few_positives"])
def test_ap_matches_a_direct_threshold_sweep(case):
    g = np.random.default_rng(abs(hash(case)) % 2**32)
    n = 400
    if case == "random":
        labels = g.random(n) < 0.3
        scores = np.clip(g.normal(0.35 + 0.3 * labels, 0.2), 0, 1)
    elif case == "ties":
        scores = g.choice([0.0, 0.25, 0.5, 1.0], n)
        labels = g.random(n) < scores * 0.8
    elif case == "on_thresholds":
        scores = g.integers(0, 101, n) / 100  # exactly the thresholds: ">=" decides
        labels = g.random(n) < 0.5
    else:
        labels = np.zeros(n, bool)
        labels[[3, 200]] = True
        scores = g.random(n)
    assert ap_of(scores, labels) == pytest.approx(sweep_ap(scores, labels), abs=1e-12)


def test_ap_of_perfect_constant_and_positive_free_predictors():
    labels = np.array([1, 0, 0, 1, 0, 0, 0, 0], bool)
    assert ap_of(labels.astype(float), labels) == pytest.approx(1.0)
    assert ap_of(np.full(8, 0.4), labels) == pytest.approx(0.25)  # the positive rate
    assert ap_of(1.0 - labels, labels) == pytest.approx(0.25)  # every threshold > 0 predicts only negatives
    assert ap_of(np.full(8, 0.4), np.zeros(8, bool)) is None
    assert ap_of(np.zeros(0), np.zeros(0, bool)) is None
    with pytest.raises(ValueError, match="probabilities"):
        histograms(torch.tensor([0.5, 1.5]), torch.tensor([True, False]))
    with pytest.raises(ValueError, match="probabilities"):
        histograms(torch.tensor([float("nan")]), torch.tensor([True]))


def test_soft_iou_and_its_degenerate_value():
    p, y = torch.tensor([0.9, 0.2, 0.0, 0.6]), torch.tensor([1.0, 0.0, 0.0, 1.0])
    want = (0.9 + 0.6) / (0.9 + 0.2 + 0.6 + 2 - 0.9 - 0.6)
    assert soft_iou(torch.tensor([(p * y).sum(), p.sum(), y.sum()])) == pytest.approx(want)
    assert soft_iou(torch.zeros(3)) is None
    assert soft_iou(torch.tensor([0.0, 0.5, 0.0])) == 0.0  # predictions without positives: IoU 0
    assert fmt(None) == "n/a" and fmt(0.5234) == "52.3"


def test_pooling_over_windows_classes_and_times():
    g = torch.Generator().manual_seed(0)
    m = BevMetrics(["vehicle", "pedestrian"], [0.0, 1.5])
    windows = []
    for _ in range(3):
        labels = torch.rand(2, 50, 2, generator=g) < 0.3
        labels[:, :, 1] &= False if not windows else True  # pedestrians only after the first window
        scores = torch.rand(2, 50, 2, generator=g, dtype=torch.float64)
        m.add(scores, labels)
        windows.append((scores, labels))
    s = m.summary()
    scores = torch.cat([w[0] for w in windows], 1)
    labels = torch.cat([w[1] for w in windows], 1)
    for c, name in enumerate(["vehicle", "pedestrian"]):
        pooled = sweep_ap(scores[:, :, c].flatten().numpy(), labels[:, :, c].flatten().numpy())
        assert s["per_class"][name]["ap"] == pytest.approx(pooled, abs=1e-12)
        for i, t in enumerate([0.0, 1.5]):
            at = sweep_ap(scores[i, :, c].numpy(), labels[i, :, c].numpy())
            assert s["per_class"][name]["per_time"][t]["ap"] == pytest.approx(at, abs=1e-12)
        p, y = scores[:, :, c].flatten(), labels[:, :, c].flatten().double()
        assert s["per_class"][name]["soft_iou"] == pytest.approx(float((p * y).sum() / (p + y - p * y).sum()))
    assert s["mAP"] == pytest.approx((s["per_class"]["vehicle"]["ap"] + s["per_class"]["pedestrian"]["ap"]) / 2)
    with pytest.raises(ValueError, match="must both be"):
        m.add(torch.rand(2, 5, 1), torch.zeros(2, 5, 1, dtype=torch.bool))


def test_a_class_without_positives_is_left_out_of_the_mean_not_nan():
    m = BevMetrics(["vehicle", "cyclist"], [0.0])
    labels = torch.zeros(1, 10, 2, dtype=torch.bool)
    labels[0, :3, 0] = True
    m.add(torch.full((1, 10, 2), 0.5, dtype=torch.float64), labels)
    s = m.summary()
    assert s["per_class"]["cyclist"]["ap"] is None
    assert s["mAP"] == pytest.approx(0.3)
    assert s["per_class"]["cyclist"]["soft_iou"] == 0.0


def scored_windows(seed, count, sharp):
    """``count`` windows of one class at one time: 60 points, 30% positive, scores noisy around the labels
    (``sharp`` near 1: a good model; 0: scores unrelated to the labels)."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(count):
        labels = torch.rand(1, 60, 1, generator=g) < 0.3
        noise = torch.rand(1, 60, 1, generator=g, dtype=torch.float64)
        out.append(((sharp * labels.double() + (1 - sharp) * noise).clamp(0, 1), labels))
    return out


def summary_of(windows):
    m = BevMetrics(["vehicle"], [0.0])
    for scores, labels in windows:
        m.add(scores, labels)
    return m.summary()


def test_paired_bootstrap_matches_resampling_the_raw_scores():
    """Each resample's mAP, recomputed in the test by a direct sweep over the raw scores of the resampled
    windows (the same draws), gives the same percentile interval; differences are paired."""
    good, noisy = scored_windows(1, 6, 0.6), scored_windows(1, 6, 0.0)
    result = paired_bootstrap({"good": summary_of(good)["per_window"], "noisy": summary_of(noisy)["per_window"]},
                              "good", samples=40, seed=3)
    picks = np.random.default_rng(3).integers(0, 6, size=(40, 6))

    def resampled_ap(windows, pick):
        return sweep_ap(torch.cat([windows[i][0].flatten() for i in pick]).numpy(),
                        torch.cat([windows[i][1].flatten() for i in pick]).numpy())

    ap_good = np.array([resampled_ap(good, p) for p in picks])
    ap_noisy = np.array([resampled_ap(noisy, p) for p in picks])
    np.testing.assert_allclose(result["models"]["good"]["mAP"], np.percentile(ap_good, [2.5, 97.5]), atol=1e-12)
    np.testing.assert_allclose(result["models"]["noisy"]["mAP_difference"],
                               np.percentile(ap_noisy - ap_good, [2.5, 97.5]), atol=1e-12)
    assert result["models"]["good"]["mAP_difference"] == [0.0, 0.0]
    assert result["models"]["noisy"]["mAP_difference"][1] < 0 and result["windows"] == 6


def test_per_window_records_add_up_to_the_pooled_metrics():
    windows = scored_windows(2, 4, 0.3)
    s = summary_of(windows)
    hist = torch.tensor(s["per_window"]["hist"]).sum(0)[0]
    assert average_precision(hist[0], hist[1]) == pytest.approx(s["mAP"], abs=1e-12)
    same = paired_bootstrap({"a": summary_of(windows[:1] * 3)["per_window"]}, "a", samples=20)
    point = summary_of(windows[:1])["mAP"]
    assert same["models"]["a"]["mAP"] == pytest.approx([point, point])  # identical windows: no spread


def test_paired_bootstrap_needs_the_same_windows_and_a_known_reference():
    a, b = summary_of(scored_windows(0, 3, 0.5))["per_window"], summary_of(scored_windows(0, 2, 0.5))["per_window"]
    with pytest.raises(ValueError, match="the same windows"):
        paired_bootstrap({"a": a, "b": b}, "a")
    with pytest.raises(ValueError, match="'reference' 'c' is not among"):
        paired_bootstrap({"a": a}, "c")
