"""Shared fixtures: the devices every op test runs on, and fresh random generators."""

import zlib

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
