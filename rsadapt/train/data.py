"""Reproducible, resumable data order for training, single process or data-parallel.

The order of an epoch is a function of (seed, epoch) only, and every sample's augmentation is seeded
by (seed, epoch, global position), so a run can be resumed in the middle of an epoch by skipping
positions, and a data-parallel run sees exactly the samples and crops of a single-process run with the
same global batch: rank r takes the global positions r, r + W, r + 2W, … of the epoch's sequence, the
partition of ``torch.utils.data.DistributedSampler`` (whose epoch permutation is not resumable).
"""
from __future__ import annotations

from typing import Any, Callable, Iterator

import numpy as np
import torch
from torch.utils.data import Dataset

from ..errors import RsadaptError

# Rounds of one epoch (when steps_per_epoch asks for more than one pass) are seeded apart by this.
_ROUND_STRIDE = 100_003


def sample_seed(seed: int, epoch: int, position: int) -> int:
    """The augmentation seed of the sample at global ``position`` of ``epoch``."""
    return int(np.random.SeedSequence([seed, epoch, position]).generate_state(1, dtype=np.uint64)[0] >> 1)


class EpochOrder:
    """The global sample sequence of each epoch and each rank's share of it, batch by batch."""

    def __init__(self, n_samples: int, *, seed: int, global_batch: int, steps_per_epoch: int | None,
                 rank: int = 0, world_size: int = 1) -> None:
        if global_batch % world_size:
            raise RsadaptError(f"global batch {global_batch} is not a multiple of world size {world_size}")
        full = n_samples // global_batch
        if steps_per_epoch is None and full == 0:
            raise RsadaptError(f"the training set has {n_samples} sample(s), fewer than the global batch "
                               f"{global_batch} (data.batch_size x world size)")
        self.n = n_samples
        self.seed = seed
        self.global_batch = global_batch
        self.steps_per_epoch = steps_per_epoch or full
        self.rank = rank
        self.world_size = world_size

    @property
    def local_batch(self) -> int:
        return self.global_batch // self.world_size

    def _sequence(self, epoch: int, length: int) -> np.ndarray:
        rounds = []
        for r in range(-(-length // self.n)):
            g = torch.Generator().manual_seed(self.seed + epoch * _ROUND_STRIDE + r)
            rounds.append(torch.randperm(self.n, generator=g).numpy())
        return np.concatenate(rounds)[:length]

    def batches(self, epoch: int, start_step: int = 0) -> Iterator[list[tuple[int, int]]]:
        """This rank's batches of ``epoch`` from ``start_step`` on: lists of (index, augmentation seed)."""
        seq = self._sequence(epoch, self.steps_per_epoch * self.global_batch)
        for step in range(start_step, self.steps_per_epoch):
            positions = step * self.global_batch + np.arange(self.local_batch) * self.world_size + self.rank
            yield [(int(seq[p]), sample_seed(self.seed, epoch, int(p))) for p in positions]


class _BatchList(torch.utils.data.Sampler):
    """A batch sampler over precomputed batches (one epoch, possibly resumed mid-way)."""

    def __init__(self, batches: list[list[tuple[int, int]]]) -> None:
        self._batches = batches

    def __iter__(self):
        return iter(self._batches)

    def __len__(self) -> int:
        return len(self._batches)


class SeededSamples(Dataset):
    """``ds[(index, seed)]``: sample ``index`` passed through ``make_transform(generator)``, with the
    generator seeded by ``seed``. Building the (cheap) transform per sample is what makes every
    augmentation a function of its seed alone, whatever the worker or the resume point; the torch
    global RNG is forked around it so a transform drawing from it cannot disturb the training RNG."""

    def __init__(self, base: Dataset, make_transform: Callable[[torch.Generator], Callable] | None) -> None:
        self.base = base
        self.make_transform = make_transform

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, item: tuple[int, int]) -> dict[str, Any]:
        index, seed = item
        sample = self.base[index]
        if self.make_transform is None:
            return sample
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return self.make_transform(torch.Generator().manual_seed(seed))(sample)


def collate(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack tensors; ``meta`` becomes a dict of lists. Samples of one batch must share their keys."""
    keys = samples[0].keys()
    out: dict[str, Any] = {}
    for key in keys:
        values = [s[key] for s in samples]
        if isinstance(values[0], torch.Tensor):
            shapes = {tuple(v.shape) for v in values}
            if len(shapes) > 1:
                raise RsadaptError(f"samples of one batch differ in {key} size {sorted(shapes)}; set data.crop "
                                   f"or data.batch_size=1")
            out[key] = torch.stack(values)
        elif isinstance(values[0], dict):
            out[key] = {k: [v.get(k) for v in values] for k in values[0]}
        else:
            out[key] = values
    return out


def epoch_loader(samples: SeededSamples, order: EpochOrder, epoch: int, start_step: int, *,
                 num_workers: int, pin_memory: bool = False) -> torch.utils.data.DataLoader:
    batches = list(order.batches(epoch, start_step))
    # an own generator: a DataLoader otherwise draws its worker base seed from the global RNG, so a
    # resumed epoch (one more loader) would leave the training RNG elsewhere than an uninterrupted one
    generator = torch.Generator().manual_seed(sample_seed(order.seed, epoch, 2**62 + start_step))
    return torch.utils.data.DataLoader(samples, batch_sampler=_BatchList(batches), collate_fn=collate,
                                       num_workers=num_workers, pin_memory=pin_memory, generator=generator,
                                       persistent_workers=False)


def train_transform_factory(crop: list[int] | None, *, flip: bool,
                            jitter: bool) -> Callable[[torch.Generator], Callable] | None:
    """``generator -> transform``: the training augmentation of the config (rsadapt.data.transforms),
    every random step drawing from the one given generator."""
    if crop is None and not flip and not jitter:
        return None
    from ..data import transforms as T

    def make(generator: torch.Generator) -> Callable:
        steps: list[Callable] = []
        if crop is not None:
            steps.append(T.RandomCrop(int(crop[0]), int(crop[1]), generator=generator))
        if flip:
            steps.append(T.HorizontalFlipSwap(generator=generator))
        if jitter:
            steps.append(T.PhotometricJitter(generator=generator))
        return steps[0] if len(steps) == 1 else T.Compose(steps)

    return make
