"""Streaming clips: every clip of a set of shards, divided between nodes and DataLoader workers, shuffled
by seed and epoch, a damaged shard skipped from its first bad clip on (`ClipStream`)."""
from __future__ import annotations

import random
import warnings

import numpy as np

from hope_data.errors import HopeError
from hope_data.images import decode_jpeg
from hope_data.shards.index import ShardRef
from hope_data.shards.inputs import _why, read_errors
from hope_data.shards.layout import ShardError
from hope_data.shards.resolve import resolve_shards
from hope_data.shards.samples import iter_shard


def _node() -> tuple[int, int]:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _worker() -> tuple[int, int]:
    from torch.utils.data import get_worker_info

    info = get_worker_info()
    return (info.id, info.num_workers) if info is not None else (0, 1)


def _pick_feature(shards: list[ShardRef], features) -> str | None:
    packed = [set(r.spec.features) for r in shards]
    common = set.intersection(*packed) if packed else set()
    if features is None:
        return None
    if features == "auto":
        every = set().union(*packed) if packed else set()
        if not every:
            return None
        if len(common) == 1 and len(every) == 1:
            return common.pop()
        raise HopeError(f"the shards carry features {', '.join(sorted(every))} (not one set in all of them); "
                        "pass features=BACKBONE_ID or features=None")
    if features not in common:
        missing = sorted({r.url.rsplit("/", 1)[0] for r in shards if features not in r.spec.features})
        raise HopeError(f"features {features!r} are not packed in {', '.join(missing)}; pack with --features {features}")
    return features


class _ClipStreamBase:
    """Clips from webdataset shards, as `Store.clip` returns them plus "meta".

    `sources`: stores, shard folders, index.json files or URLs of them. Shards are divided between
    nodes (torch.distributed) and DataLoader workers; with fewer shards than readers every reader
    scans all shards and keeps every k-th clip, so no clip is lost or doubled. Every clip is checked
    against its digest in index.json before it is yielded (`check_clips=False` skips that); a
    damaged or unsafe shard is skipped from the first bad clip on, with a warning, and counted in
    `skipped_shards` (per process); `strict=True` raises instead. `features`: "auto" gives the
    packed patch tokens as "patch_tokens" (and int8's "patch_scale") when the shards carry one set,
    a backbone id picks one, None leaves them undecoded; `self.feature` says which. `decode_images`:
    the JPEG frames as RGB uint8 by hope_data.images' rule (training's), resized to `image_size` if given.
    """

    def __init__(self, sources, split: str | None = None, shuffle_buffer: int = 0, decode_images: bool = False,
                 image_size=None, seed: int = 0, as_torch: bool = False, strict: bool = False,
                 shuffle_shards: bool | None = None, check_clips: bool = True, features="auto"):
        super().__init__()
        self.shards = resolve_shards(sources, split)
        self.split = split
        self.num_samples = sum(s.samples for s in self.shards)
        self.feature = _pick_feature(self.shards, features)
        self.feature_precision = self.shards[0].spec.features[self.feature] if self.feature else None
        self.shuffle_buffer = int(shuffle_buffer)
        self.shuffle_shards = self.shuffle_buffer > 0 if shuffle_shards is None else shuffle_shards
        self.decode_images = decode_images
        if isinstance(image_size, int):
            image_size = (image_size, image_size)
        self.image_size = tuple(image_size) if image_size is not None else None
        self.seed, self.epoch = int(seed), 0
        self.as_torch, self.strict, self.check_clips = as_torch, strict, check_clips
        self.skipped_shards = 0
        self.skipped: list[str] = []

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __iter__(self):
        shards = list(self.shards)
        if self.shuffle_shards:
            random.Random(self.seed * 1000003 + self.epoch).shuffle(shards)  # same order on every reader
        rank, world = _node()
        wid, nworkers = _worker()
        me, readers = rank * nworkers + wid, world * nworkers
        samples = self._samples(shards[me::readers] if len(shards) >= readers else shards,
                                None if len(shards) >= readers else (me, readers))
        if self.shuffle_buffer > 1:
            rng = random.Random(self.seed * 1000003 + self.epoch * 1009 + me)
            samples = _shuffled(samples, self.shuffle_buffer, rng)
        for sample in samples:
            yield self._finish(sample)

    def _samples(self, shards, modulo):
        counter = [0]

        def keep(_):
            counter[0] += 1
            return (counter[0] - 1) % modulo[1] == modulo[0]

        errors = (ShardError, HopeError, *read_errors())
        for ref in shards:
            read = 0
            try:
                for sample in iter_shard(ref, check_clips=self.check_clips, keep=keep if modulo else None,
                                         feature=self.feature):
                    read += 1
                    yield sample
            except errors as e:
                self._skip(ref, e, read)

    def _skip(self, ref: ShardRef, error: Exception, read: int) -> None:
        why = str(error) if isinstance(error, (ShardError, HopeError)) else _why(error)
        message = (f"{ref.url}: shard skipped: {why} ({read} of its {ref.samples} clips had been yielded"
                   + (", each checked against its digest)" if self.check_clips else ", unchecked)"))
        if self.strict:
            raise HopeError(message) from None
        self.skipped_shards += 1
        self.skipped.append(message)
        warnings.warn(message, RuntimeWarning, stacklevel=3)

    def _finish(self, sample: dict) -> dict:
        if self.decode_images:
            sample["images"] = self._decode_images(sample["images"], sample["meta"])
        if self.as_torch:
            import torch

            for k, v in sample.items():
                if isinstance(v, np.ndarray):
                    sample[k] = torch.from_numpy(v)
        return sample

    def _decode_images(self, jpgs: list[bytes], meta: dict) -> np.ndarray:
        where = f"clip {meta.get('track_id')}+{meta.get('start')}"
        # hope_data.images' rule (training's), at the frame's own size unless image_size is given
        frames = [decode_jpeg(jpg, self.image_size, where=f"{where}: frame {i}") if jpg else None
                  for i, jpg in enumerate(jpgs)]
        shapes = {f.shape for f in frames if f is not None}
        if len(shapes) > 1:
            raise HopeError(f"{where}: frames differ in size {sorted(shapes)}; pass image_size")
        shape = shapes.pop() if shapes else (*(self.image_size or (0, 0)), 3)
        out = np.zeros((len(frames), *shape), np.uint8)  # a frame without an image stays black
        for i, f in enumerate(frames):
            if f is not None:
                out[i] = f
        return out

    def __len__(self) -> int:
        return self.num_samples


def _shuffled(samples, size: int, rng: random.Random):
    buf = []
    for s in samples:
        if len(buf) < size:
            buf.append(s)
            continue
        i = rng.randrange(size)
        yield buf[i]
        buf[i] = s
    rng.shuffle(buf)
    yield from buf


_CLASSES: dict[str, type] = {}


def _clip_stream_class() -> type:
    """ClipStream subclasses torch's IterableDataset; built on first use so that packing and verifying
    never pay for importing torch. It is known by its public home, hope_data.shards."""
    if "ClipStream" not in _CLASSES:
        from torch.utils.data import IterableDataset

        _CLASSES["ClipStream"] = type("ClipStream", (_ClipStreamBase, IterableDataset),
                                      {"__module__": "hope_data.shards", "__doc__": _ClipStreamBase.__doc__})
    return _CLASSES["ClipStream"]
