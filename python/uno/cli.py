"""The ``uno`` command: ``uno train``, ``uno demo`` and ``uno info``.

    uno train --config small --out runs/mine optim.total_steps=2000 loss.n_pos=8192
    torchrun --nproc_per_node 8 -m uno.cli train --config paper --resume
    uno demo --out runs/demo
    uno info --preset paper
"""

import argparse
import sys
from typing import Optional, Sequence


def train(args: argparse.Namespace) -> None:
    """Trains a config on this process, or on every process torchrun started."""
    from uno.train import build_trainer, init_distributed, load_config, shutdown_distributed

    overrides = list(args.overrides) + ([f"run.out_dir={args.out}"] if args.out else [])
    cfg = load_config(args.config, overrides)
    info = init_distributed(cfg.run.device)
    try:
        trainer = build_trainer(cfg, dist_info=info, resume=args.resume)
        if info.is_main:
            print(f"training '{args.config}' from step {trainer.step} to {cfg.optim.total_steps} on "
                  f"{info.world_size} x {info.device}; outputs in {cfg.run.out_dir}")
        trainer.fit()
    finally:
        shutdown_distributed(info)


def demo(args: argparse.Namespace) -> None:
    """The main job: synthetic logs -> train the small preset -> checkpoint, logs, pictures, score."""
    from uno.train.demo import run_demo

    run_demo(args.out, steps=args.steps, overrides=args.overrides)


def info(args: argparse.Namespace) -> None:
    """Versions, the native ops and the devices they were built for, and a preset's parameter counts."""
    import torch

    import uno
    import uno_ext
    from uno.model import summary

    build = uno_ext.build_info()
    print(f"uno {uno.__version__}  torch {torch.__version__} (native library built against torch "
          f"{build['torch']}, CUDA kernels: {'yes' if build['with_cuda'] else 'no'})")
    print("devices visible now: cpu" + "".join(f", cuda:{i} ({torch.cuda.get_device_name(i)})"
                                               for i in range(torch.cuda.device_count())))
    print("native ops (torch.ops.uno) and the devices they have kernels for:")
    for op, devices in build["ops"].items():
        print(f"  {op:28s} {', '.join(devices) or '-'}")
    summary.main(["--preset", args.preset])


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="uno", description="UnO: unsupervised 4D occupancy world model")
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train a world model (torchrun-aware)")
    t.add_argument("--config", default="small", help="a shipped config name (paper, small) or a YAML path")
    t.add_argument("--out", help="output folder (sets run.out_dir)")
    t.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint.pt if it exists")
    t.add_argument("overrides", nargs="*", metavar="section.key=value", help="config overrides")
    t.set_defaults(func=train)

    d = sub.add_parser("demo", help="synthetic logs -> train the small preset -> pictures and a score")
    d.add_argument("--out", default="runs/demo", help="output folder")
    d.add_argument("--steps", type=int, default=None, help="training steps (default: the small preset's)")
    d.add_argument("overrides", nargs="*", metavar="section.key=value", help="small-config overrides")
    d.set_defaults(func=demo)

    i = sub.add_parser("info", help="versions, native ops and devices, parameter counts")
    i.add_argument("--preset", default="paper", help="model preset whose parameters to count")
    i.set_defaults(func=info)
    return p


def main(argv: Optional[Sequence[str]] = None) -> None:
    args = parser().parse_args(argv)
    args.func(args)


if __name__ == "__main__":
    main(sys.argv[1:])
