"""Rendering rate of the point cloud forecasting head: rays/s and UnO occupancy queries/s.

Paper preset: UnO (17.6 M parameters, x [-100, 150) x y [-100, 100) at 0.15625 m) and the renderer head
(2000 queries per ray every 0.1 m). One window's Z is encoded once; then ``--rays`` (times ``--scale``)
horizontal rays from the sensor are rendered in chunks of ``chunk_rays``. Only in-ROI samples are decoded,
so queries/s counts the decoded ones. Before timing, two chunk sizes must agree.
Run: ``python bench/bench_renderer.py --device cuda`` (after installing the package)
"""

import math

import torch


from common import parse_args, timeit  # noqa: E402
from uno.model import ModelConfig, UnO  # noqa: E402
from uno.model.renderer import RendererConfig, RenderHead, in_roi, ray_queries, render_rays  # noqa: E402

RAYS = 16_384
HISTORY_POINTS = 500_000  # five AV2 sweeps of ~100 k points


def random_window(cfg: ModelConfig, device, gen):
    lo = torch.tensor([cfg.x_range[0], cfg.y_range[0], -2.0, -2.4])
    hi = torch.tensor([cfg.x_range[1], cfg.y_range[1], 4.0, 0.0])
    return (lo + (hi - lo) * torch.rand(HISTORY_POINTS, 4, generator=gen)).to(device)


def horizontal_rays(n, device, gen):
    angle = 2 * math.pi * torch.rand(n, generator=gen)
    elevation = 0.05 * torch.randn(n, generator=gen)
    d = torch.stack([torch.cos(angle), torch.sin(angle), elevation], dim=1)
    origins = torch.tensor([1.35, 0.0, 1.6]).expand(n, 3)
    times = 3 * torch.rand(n, generator=gen)
    return origins.to(device), (d / d.norm(dim=1, keepdim=True)).to(device), times.to(device)


def main():
    args = parse_args(__doc__.splitlines()[0])
    device = torch.device(args.device)
    gen = torch.Generator().manual_seed(0)
    mcfg, rcfg = ModelConfig.preset("paper"), RendererConfig.preset("paper")
    model = UnO(mcfg).to(device).eval()
    head = RenderHead(rcfg).to(device).eval()
    points = random_window(mcfg, device, gen)
    with torch.no_grad():
        z = model.encode(points, torch.zeros(points.shape[0], dtype=torch.int64, device=device), 1)
    n = max(64, int(RAYS * args.scale))
    o, d, t = horizontal_rays(n, device, gen)

    chunk = rcfg.chunk_rays
    head.cfg.chunk_rays = 64
    small = render_rays(model, head, z, o[:256], d[:256], t[:256])
    head.cfg.chunk_rays = chunk
    big = render_rays(model, head, z, o[:256], d[:256], t[:256])
    torch.testing.assert_close(small, big, rtol=1e-4, atol=1e-3)

    decoded = int(in_roi(ray_queries(o, d, t, rcfg), mcfg.x_range, mcfg.y_range).sum())
    rows = []
    for precision in ("fp32", "bf16"):
        enabled = precision == "bf16" and device.type == "cuda"
        if precision == "bf16" and not enabled:
            continue

        def run():
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=enabled):
                render_rays(model, head, z, o, d, t)

        sec = timeit(run, device, repeats=args.repeats)
        rows.append((precision, n, sec, n / sec, n * rcfg.n_points / sec, decoded / sec))
    header = "| precision | rays | time (s) | rays/s | queries/s (2000 per ray) | decoded in-ROI queries/s |"
    print(header)
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for p, rays, sec, rps, qps, dps in rows:
        print(f"| {p} | {rays} | {sec:.3f} | {rps:,.0f} | {qps:,.0f} | {dps:,.0f} |")
    print(f"\ndevice {device}, chunk {rcfg.chunk_rays} rays, {decoded / (n * rcfg.n_points):.0%} of samples "
          f"inside the ROI")


if __name__ == "__main__":
    main()
