"""Which windows each process trains on at each step: shuffled epochs, split over processes, resumable."""

from typing import Iterator, List

from torch.utils.data import DistributedSampler, Sampler


class StepBatchSampler(Sampler):
    """An endless stream of this process's batches of dataset indices, starting at ``start_step``.

    Each epoch is a ``DistributedSampler`` permutation (seeded by ``seed`` and the epoch, split over
    ``world_size`` processes, the incomplete tail dropped); batch ``s`` is a pure function of the
    step, so a resumed run sees exactly the windows the uninterrupted run would have seen. Across
    processes, step ``s`` covers the same windows as one process with ``world_size`` times the batch.
    """

    def __init__(self, dataset_len: int, batch_size: int, rank: int = 0, world_size: int = 1,
                 seed: int = 0, start_step: int = 0):
        self.epoch_sampler = DistributedSampler(range(dataset_len), num_replicas=world_size, rank=rank,
                                                shuffle=True, seed=seed, drop_last=True)
        self.batch_size = batch_size
        self.batches_per_epoch = len(self.epoch_sampler) // batch_size
        if self.batches_per_epoch == 0:
            raise ValueError(f"the dataset has {dataset_len} windows, fewer than one global batch "
                             f"({batch_size} per process x {world_size} processes)")
        self.start_step = start_step

    def position(self, step: int) -> dict:
        """Where ``step`` falls: ``{"step", "epoch", "batch"}`` (batch index within the epoch)."""
        epoch, batch = divmod(step, self.batches_per_epoch)
        return {"step": step, "epoch": epoch, "batch": batch}

    def __iter__(self) -> Iterator[List[int]]:
        step, epoch, indices = self.start_step, None, []
        while True:
            where = self.position(step)
            if where["epoch"] != epoch:
                epoch = where["epoch"]
                self.epoch_sampler.set_epoch(epoch)
                indices = list(self.epoch_sampler)
            start = where["batch"] * self.batch_size
            yield indices[start:start + self.batch_size]
            step += 1

