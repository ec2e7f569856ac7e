"""Windows packed into one buffer for the data loader's workers come back as the same window dicts."""

import io
import pickle
from multiprocessing.reduction import ForkingPickler

import torch
import torch.multiprocessing  # noqa: F401  (registers the tensor reducers on ForkingPickler)

from uno.train.packing import PackedWindow, pack_windows, unpack_windows

from _train_standin import make_trainer, tiny_config
from conftest import cuda_only


def a_window(gen) -> dict:
    """Every dtype of a window, a ragged odd size (so the slots need padding), an empty tensor, a strided one."""
    return {"points": torch.randn(37, 4, generator=gen), "rays_origin": torch.randn(3, 5, generator=gen).t(),
            "rays_pos_mask": torch.rand(11, generator=gen) < 0.5, "rays_sweep": torch.arange(13) % 3,
            "boxes": torch.zeros(0, 9), "rays_time": torch.randn(7, generator=gen, dtype=torch.float64),
            "meta": {"log_id": "a", "index": 4}}


def assert_same_window(got: dict, expected: dict):
    assert list(got) == list(expected)
    for key, value in expected.items():
        if torch.is_tensor(value):
            assert got[key].dtype == value.dtype and got[key].shape == value.shape, key
            assert torch.equal(got[key], value), key
        else:
            assert got[key] == value, key


def test_a_packed_window_unpacks_to_the_same_dict(gen):
    window = a_window(gen)
    packed = PackedWindow(window)
    assert packed.buffer.dtype == torch.uint8 and packed.buffer.dim() == 1
    assert_same_window(packed.unpack(), window)
    # Through the workers' pickler: one storage crosses, the dict comes back the same.
    data = io.BytesIO()
    ForkingPickler(data, pickle.HIGHEST_PROTOCOL).dump(pack_windows([window, "not a window"]))
    batch = unpack_windows(pickle.loads(data.getvalue()))
    assert_same_window(batch[0], window)
    assert batch[1] == "not a window"
    assert len({t.untyped_storage().data_ptr() for t in batch[0].values() if torch.is_tensor(t)}) == 1


@cuda_only
def test_a_pinned_packed_window_is_the_same_dict(gen):
    window = a_window(gen)
    pinned = PackedWindow(window).pin_memory()
    assert pinned.buffer.is_pinned()
    assert_same_window(pinned.unpack(), window)


def test_training_with_loader_workers_sees_the_same_windows(tmp_path):
    """Packed windows from two worker processes give the losses of windows read in the main process."""
    losses = [make_trainer(tiny_config(tmp_path / f"w{n}", 6, f"data.num_workers={n}")).fit() for n in (0, 2)]
    assert losses[0] == losses[1]
