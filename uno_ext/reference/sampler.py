"""Pure-PyTorch reference of ``sample_ray_queries``: the same distribution as the op, drawn with
torch's RNG by inverse-CDF sampling (``cumsum`` + ``searchsorted``)."""

import torch


def _draw(weight: torch.Tensor, n: int, gen: torch.Generator, mask_name: str) -> torch.Tensor:
    """``n`` ray indices drawn with probability proportional to ``weight [R]`` (float64)."""
    if n == 0:
        return torch.empty(0, dtype=torch.int64, device=weight.device)
    cum = torch.cumsum(weight, 0)
    if weight.numel() == 0 or not cum[-1] > 0:
        raise ValueError(f"sample_ray_queries: argument {mask_name} selects no eligible ray")
    u = torch.rand(n, generator=gen, dtype=torch.float64, device=weight.device)
    index = torch.searchsorted(cum, u * cum[-1], right=True)
    return index.clamp_(max=weight.numel() - 1)


def sample_ray_queries(origins, points, times, pos_mask, neg_mask, n_pos, n_neg, delta=0.1,
                       seed=0, mode="balanced"):
    """Same arguments and returns as :func:`uno_ext.sample_ray_queries`."""
    device = origins.device
    gen = torch.Generator(device=device)
    gen.manual_seed(seed)
    direction = (points - origins).double()
    # hypot scales its arguments: no |d|^2 underflow (1e-300 m rays) or overflow (1e200 m).
    length = torch.hypot(torch.hypot(direction[:, 0], direction[:, 1]), direction[:, 2])
    valid = torch.isfinite(length) & (length > 0) & torch.isfinite(times)
    neg_len = torch.where(valid & neg_mask, length, 0.0)
    buffer_fits = (points.double().abs() + delta <= torch.finfo(points.dtype).max).all(dim=1)
    pos_len = torch.where(valid & pos_mask & buffer_fits, delta, 0.0)
    n = n_pos + n_neg
    if mode == "balanced":
        ray = torch.cat([_draw((pos_len > 0).double(), n_pos, gen, "'pos_mask'"),
                         _draw(neg_len, n_neg, gen, "'neg_mask'")])
        positive = torch.arange(n, device=device) < n_pos
    else:
        seg = neg_len + pos_len
        ray = _draw(seg, n, gen, "'pos_mask' and 'neg_mask'")
        positive = torch.rand(n, generator=gen, dtype=torch.float64, device=device) * seg[ray] \
            >= neg_len[ray]
    u = torch.rand(n, generator=gen, dtype=torch.float64, device=device)[:, None]
    s, p, d = origins[ray].double(), points[ray].double(), direction[ray]
    # The unit direction from components scaled by the largest (exact): dividing by a subnormal
    # length, rounded to a few bits, would step off the ray.
    scaled = d / d.abs().amax(1, keepdim=True)
    unit = scaled / torch.linalg.vector_norm(scaled, dim=1, keepdim=True)
    xyz = torch.where(positive[:, None], p + u * delta * unit, s + u * d)
    queries = torch.cat([xyz, times[ray, None].double()], dim=1).to(points.dtype)
    return queries, positive, ray
