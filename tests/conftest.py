"""Shared fixtures: the devices every op test runs on, fresh random generators, and the real
Argoverse 2 sample files."""

import os
import zlib
from pathlib import Path

import pytest
import torch

import uno_ext  # noqa: F401  (registers torch.ops.uno)

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def pytest_configure(config):
    """Under pytest-xdist, each worker takes its share of the cores (one each for `-n 2` on 2 cores):
    workers that each start a thread per core only contend. The processes a test starts inherit the
    share through OMP_NUM_THREADS. No result may depend on it: the ops' tests check 1 and 2 threads
    agree, and a test comparing runs bit for bit runs them with one thread count."""
    workers = os.environ.get("PYTEST_XDIST_WORKER_COUNT")
    if workers:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        threads = max(1, cores // int(workers))
        torch.set_num_threads(threads)
        os.environ["OMP_NUM_THREADS"] = str(threads)


# What `-m "not slow"` (`make test`) left out, said at the end of the run. Under pytest-xdist the workers
# collect and deselect, so each hands its count back to the controller, which prints it.
def pytest_deselected(items):
    if items:
        config = items[0].config
        config._uno_slow_left_out = (getattr(config, "_uno_slow_left_out", 0)
                                     + sum(1 for item in items if item.get_closest_marker("slow")))


def pytest_sessionfinish(session):
    if hasattr(session.config, "workeroutput"):  # an xdist worker
        session.config.workeroutput["uno_slow_left_out"] = getattr(session.config, "_uno_slow_left_out", 0)


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):  # xdist's controller, as each worker finishes
    left_out = getattr(node, "workeroutput", {}).get("uno_slow_left_out", 0)
    node.config._uno_slow_left_out = max(getattr(node.config, "_uno_slow_left_out", 0), left_out)


def pytest_terminal_summary(terminalreporter, config):
    left_out = getattr(config, "_uno_slow_left_out", 0)
    if left_out and not hasattr(config, "workeroutput"):
        terminalreporter.write_line(f"left out: {left_out} tests marked slow; `make test-slow` runs them; "
                                    "CI (.ci/run) runs both")


def pytest_generate_tests(metafunc):
    if "device" in metafunc.fixturenames:
        metafunc.parametrize("device", DEVICES)


@pytest.fixture
def gen(request):
    """A CPU generator seeded from the test's name: fresh inputs per test, reproducible on rerun."""
    g = torch.Generator()
    g.manual_seed(zlib.crc32(request.node.nodeid.encode()))
    return g


cuda_only = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


def _av2_sample() -> Path:
    """The real Argoverse 2 sample: $UNO_AV2_SAMPLE, else ../shared/data next to the repository, else
    the workplace's /work/shared/data (clones elsewhere, as CI's may be)."""
    if "UNO_AV2_SAMPLE" in os.environ:
        return Path(os.environ["UNO_AV2_SAMPLE"])
    candidates = [Path(__file__).resolve().parents[2] / "shared" / "data" / "av2_sensor_sample",
                  Path("/work/shared/data/av2_sensor_sample")]
    return next((p for p in candidates if p.is_dir()), candidates[0])


AV2_SAMPLE = _av2_sample()
needs_av2_sample = pytest.mark.skipif(not AV2_SAMPLE.is_dir(),
                                      reason=f"the Argoverse 2 sample is not at {AV2_SAMPLE}")


def strided_views(t: torch.Tensor) -> dict:
    """Non-contiguous tensors equal to ``t`` (same shape, dtype, device, values), by how they are
    laid out: ``transposed`` (the dimensions stored in reverse order, as a permuted view or a
    layout torch.compile picks), ``sliced`` (every other element of a buffer twice as long in the
    last dimension) and ``offset`` (a slice of dimension 0 starting one row into its buffer, with
    the rows padded). Layouts that ``t``'s shape cannot make non-contiguous are left out."""
    views = {}
    order = list(range(t.dim()))[::-1]
    views["transposed"] = t.permute(order).contiguous().permute(order)
    if t.dim() > 0:
        wide = torch.zeros(*t.shape[:-1], 2 * t.shape[-1], dtype=t.dtype, device=t.device)
        wide[..., ::2] = t
        views["sliced"] = wide[..., ::2]
        padded = torch.zeros(t.shape[0] + 1, *t.shape[1:-1], t.shape[-1] + 1, dtype=t.dtype,
                             device=t.device) if t.dim() > 1 else None
        if padded is not None:
            padded[1:, ..., :-1] = t
            views["offset"] = padded[1:, ..., :-1]
    return {k: v for k, v in views.items() if not v.is_contiguous()}


def assert_same_result(got: torch.Tensor, expected: torch.Tensor, exact: bool = True) -> None:
    """Bitwise equal, or (``exact=False``: a kernel that sums with float atomics, in no fixed order)
    equal to float32 rounding."""
    if exact:
        assert torch.equal(got, expected)
    else:
        torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)


def assert_strides_do_not_matter(fn, inputs: dict, grad_out: torch.Tensor, name: str, layout: str,
                                 exact: bool = True):
    """``out = fn(**inputs)`` and the gradients of every tensor input for the upstream ``grad_out``
    are the same (``assert_same_result``) when ``inputs[name]`` is replaced by its ``strided_views``
    ``layout``."""
    def run(args):
        leaves = {k: t.detach().requires_grad_() if torch.is_tensor(t) else t  # strides kept
                  for k, t in args.items()}
        out = fn(**leaves)
        out.backward(grad_out)
        return [out.detach()] + [t.grad for t in leaves.values() if torch.is_tensor(t)]

    strided = {**inputs, name: strided_views(inputs[name])[layout]}
    assert not strided[name].is_contiguous()
    for got, expected in zip(run(strided), run(inputs), strict=True):
        assert_same_result(got, expected, exact)
