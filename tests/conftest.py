"""Shared fixtures: the devices every op test runs on, fresh random generators, and the real
Argoverse 2 sample files."""

import os
import zlib
from pathlib import Path

import pytest
import torch

import uno_ext  # noqa: F401  (registers torch.ops.uno)

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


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
