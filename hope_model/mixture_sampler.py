"""The epoch order of training: indices into several sources, drawn by weight, a block's windows together,
split by DDP rank and DataLoader worker (`MixtureSampler`)."""
from __future__ import annotations

import math

import numpy as np
from torch.utils.data import Sampler

from hope_data.errors import HopeError

SHUFFLE_BLOCKS = 4  # blocks whose windows are shuffled together (per source)


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(k) for k in key]))


class MixtureSampler(Sampler[int]):
    """Indices into the concatenation of several sources, drawn by source weight, per DDP rank.

    Each draw picks a source with probability proportional to its weight (one source: always it);
    within a source, windows come without replacement from its epoch plan: blocks (see StoreClips)
    in random order, the windows of `shuffle_blocks` consecutive blocks shuffled together, a new
    plan once a source is used up. A single source thus gives every window once per epoch.

    `sources` are datasets (their `window_groups` say which windows share a block; plain lengths
    work too and treat each window alone; a StoreClips so ordered reads a block whole at its first
    window, see `eager_blocks`). Readers are the (rank, DataLoader worker) pairs; the
    draws of all readers take consecutive stretches of each source's plan, so every reader reads its
    own blocks. Batch j of a rank goes to worker j % num_workers, as torch's DataLoader sends it,
    so pass the loader's `batch_size` and `num_workers`. The order is the same on every rank given
    (seed, epoch); the ranks' indices together are the first `num_samples` draws (rounded up).
    """

    def __init__(self, sources, weights, num_samples=None, *, seed=0, rank=0, world_size=1, batch_size=None,
                 num_workers=0, shuffle_blocks=SHUFFLE_BLOCKS):
        self.lengths = [int(s) if isinstance(s, (int, np.integer)) else len(s) for s in sources]
        for s in sources:
            if hasattr(s, "eager_blocks"):
                s.eager_blocks = True  # set before the DataLoader copies the dataset into its workers
        self.groups = [np.arange(n, dtype=np.int64) if isinstance(s, (int, np.integer))
                       else np.asarray(getattr(s, "window_groups", np.arange(n)), dtype=np.int64)
                       for s, n in zip(sources, self.lengths)]
        w = np.array([float(x) if n > 0 else 0.0 for x, n in zip(weights, self.lengths)], dtype=np.float64)
        if w.sum() <= 0:
            raise HopeError("data.stores: no source has a clip of clip_len frames with a positive weight")
        self.weights = w / w.sum()
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)[:-1]]).astype(np.int64)
        total = num_samples or sum(self.lengths)
        self.per_rank = math.ceil(total / world_size)
        self.seed, self.rank, self.world_size, self.epoch, self.start = seed, rank, world_size, 0, 0
        self.batch_size = int(batch_size or self.per_rank or 1)
        self.num_workers = max(int(num_workers), 1)
        self.shuffle_blocks = max(int(shuffle_blocks), 1)

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        """`start`: indices of this rank already consumed in the epoch (resuming mid-epoch)."""
        self.epoch, self.start = epoch, start

    def __len__(self) -> int:
        return max(self.per_rank - self.start, 0)

    def _plan(self, source: int, epoch_pass: int) -> np.ndarray:
        """Window order of one pass over a source: blocks shuffled, windows shuffled within buffers."""
        groups = self.groups[source]
        rng = _rng(self.seed, self.epoch, source, epoch_pass)
        _, block = np.unique(groups, return_inverse=True)
        block_rank = rng.permutation(int(block.max()) + 1)[block]
        return np.argsort(block_rank // self.shuffle_blocks + rng.random(len(groups)), kind="stable")

    def _batch_sizes(self) -> np.ndarray:
        n, b = self.per_rank, self.batch_size
        return np.array([b] * (n // b) + ([n % b] if n % b else []), dtype=np.int64)

    def order(self) -> np.ndarray:
        """This rank's indices for the epoch (before skipping `start`)."""
        sizes = self._batch_sizes()
        workers = self.num_workers
        per_worker = np.array([sizes[w::workers].sum() for w in range(workers)], dtype=np.int64)
        readers = np.tile(per_worker, self.world_size)  # reader q = rank * workers + worker
        rng = _rng(self.seed, self.epoch, 1 << 20)
        nsrc = len(self.lengths)
        draws = np.zeros(readers.sum(), np.int64) if nsrc == 1 else rng.choice(nsrc, size=readers.sum(), p=self.weights)
        bounds = np.concatenate([[0], np.cumsum(readers)])
        mine = range(self.rank * workers, (self.rank + 1) * workers)
        streams = {q: np.empty(readers[q], np.int64) for q in mine}
        for s in range(nsrc):
            hit = draws == s
            before = np.concatenate([[0], np.cumsum([hit[bounds[q] : bounds[q + 1]].sum() for q in range(len(readers))])])
            lo, hi = before[self.rank * workers], before[(self.rank + 1) * workers]
            if hi == lo:
                continue
            n = self.lengths[s]
            passes = range(lo // n, (hi - 1) // n + 1)
            plan = np.concatenate([self._plan(s, p) for p in passes])
            base = passes[0] * n
            for q in mine:
                rows = np.flatnonzero(hit[bounds[q] : bounds[q + 1]])
                streams[q][rows] = self.offsets[s] + plan[before[q] - base + np.arange(len(rows))]
        out, taken = [], dict.fromkeys(mine, 0)
        for j, size in enumerate(sizes):
            q = self.rank * workers + j % workers
            out.append(streams[q][taken[q] : taken[q] + size])
            taken[q] += size
        return np.concatenate(out) if out else np.zeros(0, np.int64)

    def __iter__(self):
        return iter(self.order()[self.start :].tolist())
