"""UnO pseudo-labels on the real AV2 sample: positives within delta behind future returns,
negatives between origin and return, per-sample seeds in a batch, balanced and unbalanced."""


import pytest
import torch

import uno_ext
from uno.data import Av2Dataset, WindowConfig, collate_windows, pseudo_labels

from conftest import AV2_SAMPLE as ROOT, needs_av2_sample

pytestmark = needs_av2_sample
DELTA = 0.1


@pytest.fixture(scope="module")
def sample():
    return Av2Dataset(ROOT, WindowConfig(history=1, interval_s=0.1, horizon_s=0.1))[0]


def ray_args(s):
    return (s["rays_origin"], s["rays_point"], s["rays_time"], s["rays_pos_mask"], s["rays_neg_mask"])


def along_ray(s, q, ray):
    """Signed distance past the return and distance off the ray of queries q on rays ``ray``."""
    o, p = s["rays_origin"][ray].double(), s["rays_point"][ray].double()
    u = (p - o) / (p - o).norm(dim=1, keepdim=True)
    rel = q[:, :3].double() - p
    past = (rel * u).sum(1)
    off = (rel - past[:, None] * u).norm(dim=1)
    return past, off, (p - o).norm(dim=1)


def test_positives_behind_returns_negatives_before_them(sample):
    q, lab, ray = uno_ext.sample_ray_queries(*ray_args(sample), 20000, 20000, DELTA, 3, "balanced")
    assert lab[:20000].all() and not lab[20000:].any()
    past, off, length = along_ray(sample, q, ray)
    assert off.max() < 1e-3
    pos = lab
    assert sample["rays_pos_mask"][ray[pos]].all()  # positives only from future rays
    assert (past[pos] >= -1e-4).all() and (past[pos] <= DELTA + 1e-4).all()
    assert (past[~pos] <= 1e-4).all() and (past[~pos] >= -length[~pos] - 1e-4).all()
    torch.testing.assert_close(q[:, 3], sample["rays_time"][ray])
    # Both the current and the future sweep feed negatives; the negatives spread along the rays.
    assert set(sample["rays_sweep"][ray[~pos]].unique().tolist()) == {0, 1}
    frac = (-past[~pos] / length[~pos])
    assert 0.4 < float(frac.mean()) < 0.6


def test_pseudo_labels_is_the_op_per_sample_with_its_own_seed(sample):
    q, lab = pseudo_labels(sample, 500, 700, seed=9)
    assert q.shape == (1, 1200, 4) and lab.shape == (1, 1200) and q.device == sample["rays_point"].device
    q_ref, lab_ref, _ = uno_ext.sample_ray_queries(*ray_args(sample), 500, 700, DELTA, 9, "balanced")
    torch.testing.assert_close(q[0], q_ref)
    assert torch.equal(lab[0], lab_ref)
    other = dict(sample, rays_point=sample["rays_point"] * 0.5 + 1.0)  # a second, different sample
    batch = collate_windows([sample, other])
    qb, lb = pseudo_labels(batch, 500, 700, seed=9)
    assert qb.shape == (2, 1200, 4)
    torch.testing.assert_close(qb[0], q[0])
    q1, _, _ = uno_ext.sample_ray_queries(*ray_args(other), 500, 700, DELTA, 10, "balanced")
    torch.testing.assert_close(qb[1], q1)


def test_unbalanced_labels_follow_the_segments(sample):
    q, lab = pseudo_labels(sample, 5000, 5000, seed=4, mode="unbalanced")
    q_op, lab_op, ray = uno_ext.sample_ray_queries(*ray_args(sample), 5000, 5000, DELTA, 4, "unbalanced")
    assert torch.equal(lab[0], lab_op)
    past, _, _ = along_ray(sample, q_op, ray)
    assert torch.equal(lab_op, past > 0)
    # Occupied length is tiny next to free length: few positives, in proportion.
    n_future = float(sample["rays_pos_mask"].sum())
    free = float((sample["rays_point"] - sample["rays_origin"]).double().norm(dim=1).sum())
    expected = DELTA * n_future / (DELTA * n_future + free)
    assert abs(float(lab.float().mean()) - float(expected)) < 0.01
