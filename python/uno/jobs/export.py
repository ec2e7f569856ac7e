"""``uno export``: a trained UnO as a ``torch.export`` program of encode + decode (``.pt2``), the native ops
inside it as ``torch.ops.uno.*`` calls, and optionally an AOTInductor package of the same program.

The program's inputs are one window's history points [P, 4] (x, y, z m, t s <= 0, float32) and queries
[1, Q, 4] (x, y, z m, t s after t'), P and Q dynamic; its output is the occupancy logits [1, Q] (apply a
sigmoid for probabilities). The model's input checks are not in the graph (a traced program has no branch
on values): the host passes finite inputs.

Who loads it needs the ``uno`` op library registered in its process before loading:

- Python: ``import uno_ext`` (the compiled library, its fake kernels), then ``torch.export.load(path)``; or
  ``torch._inductor.aoti_load_package(path)`` for the AOTInductor package.
- C++: the AOTInductor package, loaded with ``torch::inductor::AOTIModelPackageLoader`` from libtorch, in a
  program linked with the uno kernels (their ``TORCH_LIBRARY`` registrars run at start-up): see
  ``bench/cpp/run_exported.cpp``, built by ``-DUNO_BUILD_CPP_BENCH=ON``.
"""

import json
import time
from pathlib import Path
from typing import Dict, Tuple

import torch
from torch import nn

from uno.forecaster import Forecaster


class EncodeDecode(nn.Module):
    """One window: history points [P, 4] and queries [1, Q, 4] -> logits [1, Q] (``UnO.encode`` + ``decode``)."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, points: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        """One window's points [P, 4] and queries [1, Q, 4] -> the model's logits [1, Q]."""
        batch = torch.zeros(points.shape[0], dtype=torch.int64, device=points.device)
        return self.model.decode(self.model.encode(points, batch, 1), queries)


def example_inputs(cfg, points: int = 4096, queries: int = 512, device="cpu", seed: int = 0
                   ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Random history points [points, 4] and queries [1, queries, 4] inside the ROI of ``cfg`` (ModelConfig)."""
    gen = torch.Generator().manual_seed(seed)
    lo = torch.tensor([cfg.x_range[0], cfg.y_range[0], cfg.z_range[0]])
    span = torch.tensor([cfg.x_range[1], cfg.y_range[1], cfg.z_range[1]]) - lo
    xyz = lo + torch.rand(points, 3, generator=gen) * span
    t = -torch.randint(0, 3, (points, 1), generator=gen).float() * 0.3
    q = torch.cat([lo + torch.rand(queries, 3, generator=gen) * span,
                   torch.rand(queries, 1, generator=gen) * cfg.horizon], 1)
    return torch.cat([xyz, t], 1).to(device), q[None].to(device)


def export_program(model: nn.Module, device="cpu") -> torch.export.ExportedProgram:
    """``torch.export`` of ``EncodeDecode(model)`` with the number of points and of queries dynamic."""
    module = EncodeDecode(model).to(device).eval()
    points, queries = example_inputs(model.cfg, device=device)
    dims = {"points": {0: torch.export.Dim("points", min=1)}, "queries": {1: torch.export.Dim("queries", min=1)}}
    with torch.no_grad():
        return torch.export.export(module, (points, queries), dynamic_shapes=dims)


def uno_ops(program: torch.export.ExportedProgram) -> Dict[str, int]:
    """How many calls of each ``torch.ops.uno`` op the program's graph holds."""
    counts: Dict[str, int] = {}
    for node in program.graph.nodes:
        name = str(node.target)
        if node.op == "call_function" and name.startswith("uno."):
            counts[name] = counts.get(name, 0) + 1
    return counts


def run_export(checkpoint, out, device: str = "cpu", aoti: bool = False) -> Dict:
    """Writes ``out`` (.pt2), checks the reloaded program against the eager model on fresh inputs, and with
    ``aoti`` also ``<out stem>.aoti.pt2``; returns and writes ``<out>.json`` (ops, shapes, max difference)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    model = Forecaster.from_checkpoint(checkpoint, device).model
    start = time.perf_counter()
    program = export_program(model, device)
    torch.export.save(program, str(out))
    seconds = time.perf_counter() - start
    loaded = torch.export.load(str(out))
    points, queries = example_inputs(model.cfg, points=3000, queries=777, device=device, seed=1)
    with torch.no_grad():
        eager = EncodeDecode(model)(points, queries)
        diff = float((loaded.module()(points, queries) - eager).abs().max())
    report = {"program": str(out), "ops": uno_ops(program), "inputs": {"points": "[P, 4] float32",
              "queries": "[1, Q, 4] float32"}, "output": "logits [1, Q] float32", "device": str(device),
              "export_seconds": round(seconds, 2), "max_abs_difference_vs_eager": diff}
    if aoti:
        package = out.with_name(out.stem + ".aoti.pt2")
        start = time.perf_counter()
        torch._inductor.aoti_compile_and_package(program, package_path=str(package))
        report["aoti_package"], report["aoti_seconds"] = str(package), round(time.perf_counter() - start, 2)
    out.with_suffix(".json").write_text(json.dumps(report, indent=2))
    print(f"{out}: encode + decode with {sum(report['ops'].values())} uno op calls "
          f"({', '.join(f'{k} x{v}' for k, v in report['ops'].items())}); reloaded program vs eager: max |diff| "
          f"{diff:.2e}" + (f"; AOTInductor package {report['aoti_package']}" if aoti else ""))
    return report

