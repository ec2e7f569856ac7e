"""One paper-preset UnO training step on the GPU: batch 1, 900k + 900k queries, bf16 autocast.

Builds a synthetic window with the AV2-like rig, samples balanced pseudo-labels with
``sample_ray_queries``, and times forward + BCE + backward + AdamW (median of several steps after
warm-up), reporting peak GPU memory. Usage: ``python bench/gpu_train_step.py [--steps 5]``.
"""

import argparse
import time
from dataclasses import replace

import torch
import torch.nn.functional as F

from uno.data import SyntheticConfig, SyntheticDataset, collate_windows, pseudo_labels
from uno.model import ModelConfig, UnO, parameter_counts


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--n-pos", type=int, default=900_000)
    p.add_argument("--n-neg", type=int, default=900_000)
    args = p.parse_args()
    dev = torch.device("cuda")

    t0 = time.perf_counter()
    cfg = SyntheticConfig.preset("paper")  # the AV2-like rig, ~100k points per sweep
    data = SyntheticDataset(replace(cfg, logs=1, world=replace(cfg.world, duration_s=8.0)))
    batch = collate_windows([data[0]])
    print(f"window: {batch['points'].shape[0]} history points, {batch['rays_point'].shape[0]} rays "
          f"({time.perf_counter() - t0:.1f} s to generate)")
    batch = {k: (v.to(dev) if torch.is_tensor(v) else v) for k, v in batch.items()}

    model = UnO(ModelConfig.preset("paper")).to(dev)
    print("parameters:", parameter_counts(model)["total"])
    opt = torch.optim.AdamW(model.parameters(), lr=8e-4, weight_decay=1e-4)

    def step(seed: int) -> float:
        queries, labels = pseudo_labels(batch, args.n_pos, args.n_neg, delta=0.1, seed=seed)
        with torch.autocast("cuda", dtype=torch.bfloat16):
            logits = model(batch["points"], batch["points_batch"], batch["batch_size"], queries)
        loss = F.binary_cross_entropy_with_logits(logits.float(), labels.float())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        return loss.item()

    step(0)  # warm-up (allocator, cuDNN autotune)
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    times = []
    for i in range(args.steps):
        t = time.perf_counter()
        loss = step(i + 1)
        torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
    times.sort()
    peak = torch.cuda.max_memory_allocated() / 2**30
    print(f"| card | queries | step median s | step min s | peak GiB | loss |")
    print(f"|---|---|---|---|---|---|")
    print(f"| {torch.cuda.get_device_name()} | {args.n_pos} + {args.n_neg} | "
          f"{times[len(times) // 2]:.3f} | {times[0]:.3f} | {peak:.1f} | {loss:.4f} |")


if __name__ == "__main__":
    main()
