"""A dispatch-mode probe for the ops a GPU step cannot run without the host: shared by the model and
trainer tests that keep encode, decode and the training step free of them."""

from torch.utils._python_dispatch import TorchDispatchMode


class HostDataOps(TorchDispatchMode):
    """Records the ops that build a tensor from host data (``torch.tensor(...)``: a host-to-device copy on a
    GPU) or read a device value back (``.item()``, data-dependent shapes): what CUDA graphs cannot capture."""

    HOST = ("lift_fresh", "_local_scalar_dense", "nonzero", "masked_select", "_unique2", "unique_dim")

    def __init__(self):
        super().__init__()
        self.seen = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func.overloadpacket.__name__ in self.HOST:
            self.seen.append(str(func))
        return func(*args, **(kwargs or {}))
