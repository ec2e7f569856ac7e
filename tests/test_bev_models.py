"""The BEV models: UnO + psi starts as UnO's occupancy at z = psi, the frozen variants update only what
they say, ImplicitO ignores z, and MP3's forward warping against a brute-force splat written here."""

import pytest
import torch

from uno.model import ModelConfig, UnO
from uno.model.bev_head import BevUnO, ImplicitO
from uno.model.mp3 import MP3, warp_forward

CFG = ModelConfig.preset("small", dropout=0.1)


def _window(gen, n=400):
    points = torch.cat([torch.rand(n, 2, generator=gen) * 30 - 15, torch.rand(n, 1, generator=gen) * 3,
                        -torch.rand(n, 1, generator=gen)], 1)
    queries = torch.cat([torch.rand(1, 64, 2, generator=gen) * 30 - 15, torch.rand(1, 64, 1, generator=gen) * 3], 2)
    return points, torch.zeros(n, dtype=torch.int64), queries


def test_bev_uno_starts_as_uno_at_z_psi_with_a_copy_per_class():
    gen = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    uno = UnO(CFG).eval()
    for p in uno.decoder.logit.parameters():  # a non-trivial pre-trained output layer
        p.data.normal_(generator=gen)
    points, batch, q = _window(gen)
    bev = BevUnO.from_uno(uno, classes=3, psi_init=1.25).double().eval()
    # float64 (the float32 weights exactly): the class logits come from a matrix product of 3 columns,
    # UnO's from one of 1, which a BLAS may sum in another order; float64 keeps that rounding near
    # 1e-15, far inside the tolerance, on any CPU and BLAS.
    uno, points, q = uno.double(), points.double(), q.double()
    with torch.no_grad():
        z = uno.encode(points, batch, 1)
        want = uno.decode(z, torch.cat([q[..., :2], torch.full_like(q[..., :1], 1.25), q[..., 2:]], -1))
        got = bev(points, batch, 1, q)
    assert got.shape == (1, 64, 3)
    for c in range(3):
        torch.testing.assert_close(got[..., c], want, rtol=0, atol=1e-6)
    assert bev.psi.item() == 1.25
    # The UnO given is untouched (its decoder still has one output).
    assert uno.decoder.logit.out_features == 1


@pytest.mark.parametrize("trainable", ["all", "decoder", "head"])
def test_what_each_fine_tuning_mode_updates(trainable):
    gen = torch.Generator().manual_seed(1)
    bev = BevUnO(CFG, classes=1, trainable=trainable).train()
    points, batch, q = _window(gen)
    bev(points, batch, 1, q).sum().backward()
    has = {name: p.grad is not None and bool(p.grad.abs().sum() > 0) for name, p in bev.named_parameters()}
    assert has["psi"] and has["uno.decoder.logit.weight"]
    assert has["uno.decoder.query_in.weight"] == (trainable != "head")
    assert has["uno.backbone.stem.0.weight" if "uno.backbone.stem.0.weight" in has else
               next(n for n in has if n.startswith("uno.backbone."))] == (trainable == "all")
    frozen_encoder = trainable != "all"
    assert all(not m.training for m in bev.uno.backbone.modules()) == frozen_encoder
    assert all(m.training for n, m in bev.uno.decoder.named_children() if n != "logit") == (trainable != "head")


def test_implicito_has_xyt_queries_and_trains_from_scratch():
    gen = torch.Generator().manual_seed(2)
    model = ImplicitO(CFG, classes=2).eval()
    assert model.uno.decoder.query_in.in_features == 3 and model.uno.decoder.offset_query.in_features == 3
    points, batch, q = _window(gen)
    assert model(points, batch, 1, q).shape == (1, 64, 2)
    with pytest.raises(ValueError, match=r"\[B, Q, 3\]"):
        model(points, batch, 1, torch.zeros(1, 4, 4))


def brute_warp(occ, flow, cell):
    """1 - prod over source cells of (1 - w o), bilinear weights of each destination, by loops."""
    b, c, h, w = occ.shape
    free = torch.ones_like(occ)
    for bi in range(b):
        for r in range(h):
            for col in range(w):
                u = col + float(flow[bi, 0, r, col]) / cell
                v = r + float(flow[bi, 1, r, col]) / cell
                u0, v0 = int(torch.floor(torch.tensor(u))), int(torch.floor(torch.tensor(v)))
                for cu, cv in ((u0, v0), (u0 + 1, v0), (u0, v0 + 1), (u0 + 1, v0 + 1)):
                    wt = (1 - abs(u - cu)) * (1 - abs(v - cv))
                    if 0 <= cu < w and 0 <= cv < h:
                        free[bi, :, cv, cu] *= 1 - wt * occ[bi, :, r, col]
    return 1 - free


def test_forward_warp_matches_brute_force_and_moves_mass():
    gen = torch.Generator().manual_seed(3)
    occ = torch.rand(2, 2, 5, 6, generator=gen, dtype=torch.float64) * 0.9
    flow = torch.randn(2, 2, 5, 6, generator=gen, dtype=torch.float64) * 0.8
    torch.testing.assert_close(warp_forward(occ, flow, 0.5), brute_warp(occ, flow, 0.5))
    still = warp_forward(occ, torch.zeros_like(flow), 0.5)
    torch.testing.assert_close(still, occ)
    one = torch.zeros(1, 1, 4, 4, dtype=torch.float64)
    one[0, 0, 1, 1] = 0.7
    moved = warp_forward(one, torch.tensor([1.0, 0.0], dtype=torch.float64).view(1, 2, 1, 1).expand(1, 2, 4, 4), 0.5)
    assert moved[0, 0, 1, 3] == pytest.approx(0.7) and moved.sum() == pytest.approx(0.7)  # 1 m = 2 cells in x
    occ.requires_grad_(True)
    flow.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda o, f: warp_forward(o, f, 0.5), (occ, flow * 0.3 + 0.1))


def test_mp3_decodes_steps_and_interpolates_between_them():
    gen = torch.Generator().manual_seed(4)
    model = MP3(CFG, classes=1, horizon=3.0, time_step=0.5).eval()
    for p in model.out.parameters():
        p.data.normal_(generator=gen).mul_(0.1)
    points, batch, _ = _window(gen)
    with torch.no_grad():
        grids = model.encode(points, batch, 1)
        assert grids.shape == (1, 7, 1) + tuple(s * 2 for s in CFG.z_shape)
        # A query at a cell centre at t = 1.0 s (step 2) reads that cell; at 1.25 s the mean of steps 2 and 3.
        r, c = 20, 30
        x = CFG.x_range[0] + (c + 0.5) * model.cell
        y = CFG.y_range[0] + (r + 0.5) * model.cell
        p = torch.sigmoid(model.decode(grids, torch.tensor([[[x, y, 1.0], [x, y, 1.25]]])))[0, :, 0]
    assert float(p[0]) == pytest.approx(float(grids[0, 2, 0, r, c]), abs=1e-5)
    assert float(p[1]) == pytest.approx(float(grids[0, 2:4, 0, r, c].mean()), abs=1e-5)
    with pytest.raises(ValueError, match="must divide"):
        MP3(CFG, 1, horizon=3.0, time_step=0.7)
