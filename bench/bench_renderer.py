"""Rendering rate of the point cloud forecasting read-outs: rays/s of the learned renderer, the thresholds and
the expected depth, and UnO occupancy queries/s.

Paper preset: UnO (17.6 M parameters, x [-100, 150) x y [-100, 100) at 0.15625 m) and the renderer head
(2000 queries per ray every 0.1 m); ``UNO_BENCH_PRESET=medium`` takes the medium model (0.3125 m). One
window's Z is encoded once; then ``--rays`` (times ``--scale``) horizontal rays from the sensor are read out
as ``uno eval`` reads them (``uno.eval.baselines``: inference mode, bf16 autocast on CUDA, ``chunk_rays``
rays per decoder call, only in-ROI samples decoded), each chunk size of ``CHUNKS``; then the learned renderer
at the largest chunk once more with the decoder through ``torch.compile(dynamic=True)`` (``--no-compile``
skips it; its depths must match the eager ones first). Before timing, two chunk sizes must agree. Goal:
>= 2e5 rays/s for the learned renderer and the thresholds at the paper preset on one H100.
Run: ``python bench/bench_renderer.py --device cuda`` (after installing the package)
"""

import dataclasses
import math
import os

import torch

from common import parse_args, timeit  # noqa: E402
from uno.eval import baselines  # noqa: E402
from uno.eval.ray_training import encode_window  # noqa: E402
from uno.model import ModelConfig, UnO  # noqa: E402
from uno.model.renderer import RendererConfig, RenderHead, in_roi, inference_autocast, ray_queries  # noqa: E402

RAYS = 65_536
HISTORY_POINTS = 500_000  # five AV2 sweeps of ~100 k points (times --scale, at least 10 000)
CHUNKS = (512, 1024, 2048, 4096)
THRESHOLDS = (0.5, 0.8, 0.9, 0.95)


def random_window(cfg: ModelConfig, points: int, device, gen):
    lo = torch.tensor([cfg.x_range[0], cfg.y_range[0], -2.0, -2.4])
    hi = torch.tensor([cfg.x_range[1], cfg.y_range[1], 4.0, 0.0])
    return (lo + (hi - lo) * torch.rand(points, 4, generator=gen)).to(device)


def horizontal_rays(n, device, gen):
    angle = 2 * math.pi * torch.rand(n, generator=gen)
    elevation = 0.05 * torch.randn(n, generator=gen)
    d = torch.stack([torch.cos(angle), torch.sin(angle), elevation], dim=1)
    origins = torch.tensor([1.35, 0.0, 1.6]).expand(n, 3)
    times = 3 * torch.rand(n, generator=gen)
    return {"origins": origins.to(device), "directions": (d / d.norm(dim=1, keepdim=True)).to(device),
            "times": times.to(device)}


def main():
    args = parse_args(__doc__.splitlines()[0], switches=(("--no-compile", "skip the compiled-decoder row"),))
    device = torch.device(args.device)
    gen = torch.Generator().manual_seed(0)
    preset = os.environ.get("UNO_BENCH_PRESET", "paper")
    mcfg, base = ModelConfig.preset(preset), RendererConfig.preset(preset)
    model = UnO(mcfg).to(device).eval()
    head = RenderHead(base).to(device).eval()
    sample = {"points": random_window(mcfg, max(10_000, int(HISTORY_POINTS * args.scale)), device, gen)}
    n = max(64, int(RAYS * args.scale))
    rays = horizontal_rays(n, device, gen)
    few = {k: v[:256] for k, v in rays.items()}

    def readouts(chunk):
        head.cfg = dataclasses.replace(base, chunk_rays=chunk)
        return baselines.UnOReadouts(model, head, THRESHOLDS)

    small, big = readouts(64)(sample, few), readouts(256)(sample, few)
    for name in small:  # bf16 on CUDA: chunking must not change more than rounding
        torch.testing.assert_close(small[name], big[name], rtol=2e-2, atol=0.2)

    decoded = int(in_roi(ray_queries(rays["origins"], rays["directions"], rays["times"], base),
                         mcfg.x_range, mcfg.y_range).sum())
    def encode():
        with torch.inference_mode(), inference_autocast(device):
            encode_window(model, sample, device)

    encode_s = timeit(encode, device, repeats=args.repeats)
    rows = []

    def time_readout(name, chunk, method):
        sec = timeit(lambda: method(sample, rays), device, repeats=args.repeats)
        read = max(sec - encode_s, 1e-9)  # a call encodes the window once, then reads the rays
        rows.append((name, chunk, sec, n / read, decoded / read))

    for chunk in [c for c in CHUNKS if c <= n] or [n]:
        cfg = dataclasses.replace(base, chunk_rays=chunk)
        head.cfg = cfg
        cases = {"learned renderer": baselines.LearnedRendering(model, head),
                 "threshold 0.5": baselines.ThresholdRendering(model, cfg, 0.5),
                 "learned + 4 thresholds (one decode)": baselines.UnOReadouts(model, head, THRESHOLDS),
                 "expected depth": baselines.ExpectedDepthRendering(model, cfg)}
        for name, method in cases.items():
            time_readout(name, chunk, method)
    if not args.no_compile:  # the last chunk size again, the decoder's kernels fused by inductor
        eager = baselines.LearnedRendering(model, head)(sample, few)
        model.decoder = torch.compile(model.decoder, dynamic=True)
        method = baselines.LearnedRendering(model, head)
        torch.testing.assert_close(method(sample, few), eager, rtol=2e-2, atol=0.2)
        time_readout("learned renderer, compiled decoder", chunk, method)
    print(f"| read-out ({preset} preset) | chunk (rays) | call for {n} rays (s) | rays/s (read-out) | decoded "
          f"in-ROI queries/s |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, chunk, sec, rps, dps in rows:
        print(f"| {name} | {chunk} | {sec:.3f} | {rps:,.0f} | {dps:,.0f} |")
    best = max(r[3] for r in rows if r[0].startswith("learned renderer"))
    print(f"\ndevice {device}, {base.n_points} samples per ray, {decoded / (n * base.n_points):.0%} of samples "
          f"inside the ROI; encoding the window: {encode_s:.3f} s (excluded from rays/s); best learned-renderer "
          f"rate {best:,.0f} rays/s (goal 200,000)")


if __name__ == "__main__":
    main()
