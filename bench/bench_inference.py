"""End-to-end latency of a BEV occupancy forecast: ``UnO.encode`` of 5 input sweeps, then one
``UnO.decode`` of a whole BEV grid at every forecast time, on one device.

Input: the first window of the synthetic world of ``--preset`` (default paper on CUDA, small on
the CPU; paper: the AV2-like rig, about 100k points per sweep) with 5 history sweeps, as the
paper's AV2 windows (0.6 s apart at the paper preset, the small preset's 0.3 s otherwise). The
model of the same preset is freshly initialised (latency does not depend on the weights) and in
eval mode.

Grid (``--grid``), centred on the ego vehicle and clipped to the model's ROI (the small preset's
40 m ROI keeps a 32 m square):
  issue     140 m x 140 m at 0.4 m (350 x 350) at t = 0, 0.5, ..., 3.0 s: 857,500 queries, the grid
            of the latency goal (the appendix's extent at the main text's resolution and times);
  main      the paper's main-text BEV grid, 80 m x 80 m at 0.4 m (200 x 200), t = 0, 0.5, ..., 3.0 s;
  appendix  the paper's appendix grid, 140 m x 140 m at 0.2 m (700 x 700), t = 0, 0.6, ..., 3.0 s.
One query per cell and time, at z = ``--height`` (1.0 m): the paper's BEV head queries (x, y, t)
with z replaced by a learned scalar psi, so its decode costs one query per cell and time, as here.

Modes (``--modes``): ``eager`` float32 under no_grad; ``bf16`` inference_mode + bf16 autocast;
``compile`` the bf16 mode with encode and decode each through ``torch.compile(mode=
--compile-mode)``; ``graphs`` the bf16 mode captured in CUDA graphs (the forecast, and the decode
alone) and replayed (CUDA only). ``compile`` and ``graphs`` may fail (a host synchronization in
the model cannot be captured): the row then says why and the other modes still run. Each mode
is first checked against eager float32: the RMS difference of its logits over the grid, relative
to the spread (standard deviation) of the eager logits, must stay under MAX_RELATIVE_ERROR
(bf16 gives a few per cent with fresh weights; decoding a wrong map gives more than 1); then timed: encode, decode and end to end, median of ``--repeats`` synchronized runs;
decode queries/s = queries / decode time. Goal (H100): end to end <= 25 ms, decode
>= 3e8 queries/s.

    python bench/bench_inference.py [--preset paper|small] [--device cuda|cpu] [--grid issue]
        [--modes eager bf16 compile graphs] [--compile-mode reduce-overhead] [--repeats 10]
"""

import argparse
import contextlib
import time
import traceback
from dataclasses import replace

import torch

import uno_ext

from uno.data import SyntheticConfig, SyntheticDataset, collate_windows
from uno.model import ModelConfig, UnO
from uno.viz.forecast import bev_queries

from common import describe, timeit

HISTORY = 5
GRIDS = {
    "issue": (140.0, 0.4, [0.5 * i for i in range(7)]),
    "main": (80.0, 0.4, [0.5 * i for i in range(7)]),
    "appendix": (140.0, 0.2, [0.6 * i for i in range(6)]),
}
MODES = ("eager", "bf16", "compile", "graphs")
MAX_RELATIVE_ERROR = 0.2


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", choices=("paper", "small"), default=None,
                   help="default: paper on CUDA, small on the CPU")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--grid", choices=sorted(GRIDS), default="issue")
    p.add_argument("--height", type=float, default=1.0, help="z of every query (m)")
    p.add_argument("--extent", type=float, default=None,
                   help="side of the grid's square (m), replacing the grid's own (quick runs)")
    p.add_argument("--modes", nargs="+", choices=MODES, default=None,
                   help="default: all on CUDA, eager and bf16 on the CPU")
    p.add_argument("--compile-mode", default="reduce-overhead",
                   choices=("default", "reduce-overhead", "max-autotune",
                            "max-autotune-no-cudagraphs"))
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (CPU)")
    p.add_argument("--markdown", action="store_true", help="accepted: the table is Markdown")
    args = p.parse_args()
    if args.extent is not None and not args.extent > 0:
        p.error(f"argument --extent must be > 0, got {args.extent}")
    if args.repeats < 1 or args.warmup < 0:
        p.error(f"arguments --repeats >= 1 and --warmup >= 0 expected, got {args.repeats}, "
                f"{args.warmup}")
    cuda = torch.device(args.device).type == "cuda"
    if args.preset is None:
        args.preset = "paper" if cuda else "small"
    if args.modes is None:
        args.modes = list(MODES) if cuda else ["eager", "bf16"]
    if "graphs" in args.modes and not cuda:
        p.error("argument --modes: 'graphs' needs a CUDA device")
    if args.threads:
        torch.set_num_threads(args.threads)
    return args


def history_window(preset: str) -> dict:
    """The first window of the preset's synthetic world, with HISTORY input sweeps (collated)."""
    cfg = SyntheticConfig.preset(preset)
    cfg = replace(cfg, logs=1, world=replace(cfg.world, duration_s=8.0),
                  window=replace(cfg.window, history=HISTORY))
    return collate_windows([SyntheticDataset(cfg)[0]])


def grid_queries(cfg: ModelConfig, grid: str, height: float, extent=None) -> tuple:
    """(queries [1, T * rows * cols, 4], (T, rows, cols)): the BEV grid ``grid`` (its square's
    side replaced by ``extent`` metres if given) centred on the ego vehicle, clipped to the
    largest centred square inside the ROI."""
    side, cell, times = GRIDS[grid]
    extent = side if extent is None else extent
    half = min(extent / 2, -cfg.x_range[0], cfg.x_range[1], -cfg.y_range[0], cfg.y_range[1])
    half = cell * max(1, int(half / cell + 1e-9))
    roi = ((-half, half), (-half, half))
    per_time = [bev_queries(roi, cell, [height], t) for t in times]
    rows, cols = per_time[0][1]
    return torch.cat([q for q, _ in per_time])[None], (len(times), rows, cols)


class Forecast:
    """encode, decode and the end-to-end forecast of one mode as callables of no arguments, each
    returning its output (Z [1, rows, cols, F] or logits [1, Q])."""

    def __init__(self, model: UnO, mode: str, window: dict, queries: torch.Tensor, compile_mode: str):
        self.device = queries.device
        self.bf16 = mode != "eager"
        self.graphs = mode == "graphs"
        self.args = self.inputs(window)
        self.queries = queries
        encode, decode = model.encode, model.decode
        if mode == "compile":
            encode = torch.compile(encode, mode=compile_mode, dynamic=False)
            decode = torch.compile(decode, mode=compile_mode, dynamic=False)
        self._encode, self._decode = encode, decode
        self.mark_step = mode == "compile" and "reduce-overhead" in compile_mode
        # The map the decode-alone timing reads; a copy, since compiled CUDA graphs overwrite
        # their outputs on replay.
        with self.context():
            self.z = encode(*self.args).clone()
        self.encode, self.decode, self.forecast = self._run_encode, self._run_decode, self._run_forecast
        if mode == "graphs":
            self.encode = self._captured(self._run_encode)
            self.decode = self._captured(self._run_decode)
            self.forecast = self._captured(self._run_forecast)

    @staticmethod
    def inputs(window: dict) -> tuple:
        """encode's arguments from a collated window."""
        return window["points"], window["points_batch"], int(window["batch_size"])

    def context(self):
        stack = contextlib.ExitStack()
        if self.bf16:
            # Deployed inference trusts its inputs: no value checks, so no step waits for the GPU
            # (and a CUDA graph can capture the whole forecast).
            stack.enter_context(uno_ext.value_checks(False))
            stack.enter_context(torch.inference_mode())
            # Cached casts of the weights must not outlive a captured graph's memory.
            stack.enter_context(torch.autocast(self.device.type, dtype=torch.bfloat16,
                                               cache_enabled=not self.graphs))
        else:
            stack.enter_context(torch.no_grad())
        return stack

    def _step(self):
        if self.mark_step:  # compiled CUDA graphs: a new iteration may reuse the last outputs' memory
            torch.compiler.cudagraph_mark_step_begin()

    def _run_encode(self):
        self._step()
        with self.context():
            return self._encode(*self.args)

    def _run_decode(self):
        self._step()
        with self.context():
            return self._decode(self.z, self.queries)

    def _run_forecast(self):
        self._step()
        with self.context():
            return self._decode(self._encode(*self.args), self.queries)

    def _captured(self, fn):
        """fn captured in a CUDA graph (after warm-up on a side stream) -> replay returning its output.
        A host synchronization cannot be captured: the first warm-up runs with synchronizations as
        errors, so that one is reported with where it happened instead of a failed capture."""
        side = torch.cuda.Stream(self.device)
        side.wait_stream(torch.cuda.current_stream(self.device))
        with torch.cuda.stream(side):
            no_host_sync(fn)
            fn()
        torch.cuda.current_stream(self.device).wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            out = fn()

        def replay():
            graph.replay()
            return out

        return replay


def no_host_sync(fn) -> None:
    """Runs fn with CUDA host synchronizations as errors; raises one naming the project's source
    line that synchronized."""
    torch.cuda.set_sync_debug_mode("error")
    try:
        fn()
    except RuntimeError as e:
        ours = [f for f in traceback.extract_tb(e.__traceback__)
                if "/uno/" in f.filename or "/uno_ext/" in f.filename]
        where = "" if not ours else \
            f" at {ours[-1].filename.split('/python/')[-1]}:{ours[-1].lineno} ({ours[-1].line})"
        raise RuntimeError(f"host synchronization{where}: {str(e).splitlines()[0]}") from e
    finally:
        torch.cuda.set_sync_debug_mode("default")


def relative_error(logits: torch.Tensor, expected: torch.Tensor) -> float:
    """RMS of logits - expected over the standard deviation of expected."""
    return ((logits.float() - expected).pow(2).mean().sqrt() / expected.std()).item()


def run_mode(model, mode, window, queries, args, expected):
    """(encode, decode, forecast seconds), the relative error of its logits against
    ``expected`` (eager float32), peak GiB (CUDA) and setup seconds
    (building the mode and its first encode: compilation, capture) of ``mode``."""
    device = queries.device
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
    t0 = time.perf_counter()
    f = Forecast(model, mode, window, queries, args.compile_mode)
    setup = time.perf_counter() - t0
    # The decode of the map this mode encoded; a replayed graph's forecast too.
    checked = [f.decode] + ([f.forecast] if mode == "graphs" else [])
    error = max(relative_error(fn(), expected) for fn in checked)
    if not error < MAX_RELATIVE_ERROR:
        raise AssertionError(f"mode {mode}: logits differ from eager float32 by {error:.3g} of "
                             f"their spread (RMS; at most {MAX_RELATIVE_ERROR})")
    times = [timeit(fn, device, args.repeats, args.warmup)
             for fn in (f.encode, f.decode, f.forecast)]
    peak = torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None
    return times, error, peak, setup


def main() -> None:
    args = parse_args()
    device = torch.device(args.device)
    t0 = time.perf_counter()
    window = history_window(args.preset)
    window = {k: (v.to(device) if torch.is_tensor(v) else v) for k, v in window.items()}
    cfg = ModelConfig.preset(args.preset)
    queries, (T, rows, cols) = grid_queries(cfg, args.grid, args.height, args.extent)
    queries = queries.to(device)
    n = queries.shape[1]
    torch.manual_seed(0)
    model = UnO(cfg).to(device).eval()
    print(f"# BEV forecast on {describe(device)}, torch {torch.__version__}: preset {args.preset}, "
          f"{window['points'].shape[0]} points in {HISTORY} sweeps, grid {args.grid} "
          f"{rows} x {cols} x {T} times at z = {args.height} m = {n} queries "
          f"(inputs ready in {time.perf_counter() - t0:.1f} s)")
    # The baseline every mode is checked against.
    with torch.no_grad():
        expected = model.decode(model.encode(*Forecast.inputs(window)), queries)
    print("| mode | encode ms | decode ms | end to end ms | decode queries/s | error vs eager | "
          "peak GiB | setup s |")
    print("|---|---|---|---|---|---|---|---|")
    # In MODES order: graphs last, since a failed capture may leave the stream unusable.
    for mode in [m for m in MODES if m in args.modes]:
        label = f"compile ({args.compile_mode})" if mode == "compile" else mode
        try:
            (enc, dec, e2e), error, peak, setup = run_mode(model, mode, window, queries, args,
                                                           expected)
        except Exception as e:  # noqa: BLE001 (compile and graphs may not work: say why)
            if mode in ("eager", "bf16") or isinstance(e, AssertionError):
                raise
            print(f"| {label} | failed: {type(e).__name__}: {str(e).splitlines()[0][:200]} "
                  f"| | | | | | |")
            continue
        peak_s = "-" if peak is None else f"{peak:.2f}"
        print(f"| {label} | {enc * 1e3:.2f} | {dec * 1e3:.2f} | {e2e * 1e3:.2f} | {n / dec:.3g} | "
              f"{error:.2g} | {peak_s} | {setup:.1f} |")


if __name__ == "__main__":
    main()
