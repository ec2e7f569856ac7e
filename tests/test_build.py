import torch

import uno_ext


def test_every_op_is_registered_with_a_cpu_kernel():
    info = uno_ext.build_info()
    assert info["version"] == uno_ext.__version__
    assert info["torch"] == torch.__version__.split("+")[0]
    for op, devices in info["ops"].items():
        assert hasattr(torch.ops.uno, op), op
        assert "cpu" in devices, f"{op} has no CPU kernel: {devices}"
        if info["with_cuda"]:
            assert "cuda" in devices, f"{op} was built with CUDA but has no CUDA kernel"
