"""Clips for VertexFormer: zarr stores (random access), webdataset shards (streamed), mixtures.

A sample is one clip of T frames as numpy arrays: MANO parameters (posed into hand-local vertices
later, batched, by `HandPoser`), labels with their masks (frames without MANO are masked out),
and either cached patch tokens or 224x224 RGB frames for the frozen backbone.

Reading a store (docs/data_pipeline.md): clips overlap (T = 10, stride 5), so `StoreClips` reads
a block of frames of one track once (every field it needs, in one read per array) and cuts its
windows from memory; `MixtureSampler` orders each epoch so that the windows of a block arrive
together at the same DataLoader worker. The MANO input is the store's own (`hand_input="gt"`)
or an estimate set attached with `hope-convert attach-mano`; the labels are always the store's.
"""
from __future__ import annotations

import json
import math
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset, IterableDataset

from hope_data.errors import HopeError
from hope_data.features import SCALE, TOKENS, precision_of, scale_path, tokens_path
from hope_data.images import MODEL_INPUT_SIZE, decode_jpegs
from hope_data.mano import left_model_of

# In their own modules (the MANO posing module, the epoch order); still importable from here.
from hope_model.hand_poser import HandPoser
from hope_model.mixture_sampler import SHUFFLE_BLOCKS, MixtureSampler  # noqa: F401
from hope_model.subset_windows import count_selected_labels, subset_windows

LABEL_FIELDS = ("pressure", "pressure_valid", "contact", "contact_valid")
MANO_FIELDS = ("mano_hand_pose", "mano_global_orient", "mano_transl", "mano_betas", "mano_valid")
MANO_INPUTS = ("mano_hand_pose", "mano_global_orient", "mano_transl", "mano_betas")  # masked by mano_valid
IMAGE_SIZE = MODEL_INPUT_SIZE
BLOCK_FRAMES = 256  # frames of one track read at once (plus clip_len - 1 so every window fits one block)
BLOCK_CACHE_MB = 2048  # decoded blocks kept per process (each DataLoader worker has its own)


def decode_frames(jpegs: list[bytes], size: int = IMAGE_SIZE, where: str = "image") -> np.ndarray:
    """JPEG bytes -> (N, size, size, 3) uint8 RGB, bilinear resize (the DINOv3 processor's): the one JPEG
    rule of hope_data.images, which feature extraction, the shard reader and hope-predict share."""
    return decode_jpegs(jpegs, size, where=where)


def clip_to_sample(clip: dict, *, side: str, source_index: int = 0, where: str = "clip",
                   left_model: str = "fixed") -> dict[str, np.ndarray]:
    """A store/shard clip dict (schema field names) -> a training sample (model field names).

    ``left_model`` (hope_data.mano.LEFT_MODELS): the left MANO model the clip's betas belong to.

    Frames without a hand input (mano_valid false) keep zero inputs, the schema's fill, whatever
    the source holds there; a frame marked valid with a non-finite value is an error.
    """
    mano_valid = np.asarray(clip["mano_valid"], dtype=bool)
    inputs = {}
    for name in MANO_INPUTS:
        x = np.asarray(clip[name], dtype=np.float32)
        bad = mano_valid & ~np.isfinite(x).all(axis=1)
        if bad.any():
            raise HopeError(f"{where}: field '{name}' is not finite at frame {int(np.flatnonzero(bad)[0])} "
                            "although 'mano_valid' is true")
        inputs[name] = np.where(mano_valid[:, None], x, np.float32(0))
    sample = {
        "hand_pose": inputs["mano_hand_pose"],
        "betas": inputs["mano_betas"],
        "global_orient": inputs["mano_global_orient"],
        "transl": inputs["mano_transl"],
        "mano_valid": mano_valid,
        "pressure": np.asarray(clip["pressure"], dtype=np.float32),
        "contact": np.asarray(clip["contact"], dtype=bool),
        # A frame without a hand has no input to predict from: its labels do not count.
        "pressure_valid": np.asarray(clip["pressure_valid"], dtype=bool) & mano_valid[:, None],
        "contact_valid": np.asarray(clip["contact_valid"], dtype=bool) & mano_valid[:, None],
        "is_left": np.asarray(side == "left"),
        "left_as_released": np.asarray(side == "left" and left_model == "as-released"),
        "source": np.asarray(source_index, dtype=np.int64),
        "frame_mask": np.ones(len(mano_valid), dtype=bool),  # frames a metric counts (evaluation)
    }
    if "timestamp_ns" in clip:  # seconds from the clip's first frame (model.motion_input's velocities)
        ts = np.asarray(clip["timestamp_ns"], dtype=np.int64)
        sample["time_s"] = ((ts - ts[0]) / 1e9).astype(np.float32)
    return sample


@dataclass
class SourceInfo:
    """What a checkpoint records about one data source."""

    name: str
    path: str = ""
    weight: float = 1.0
    pressure_unit: str | None = None
    has_pressure: bool = True
    schema_version: str | None = None
    manifest_sha256: str | None = None
    extra: dict = field(default_factory=dict)
    hand_input: str = "gt"  # "gt" or the estimate set fed as MANO input
    mano_standin: bool = False  # the store was made with the generated stand-in hand, not MANO
    backbone_id: str | None = None  # cached patch tokens used (None: no image features)
    backbone_standin: bool = False  # those tokens come from the weight-free stand-in backbone
    feature_precision: str | None = None  # float16 | int8
    feature_channels: int | None = None  # C of the cached tokens (must equal model.patch_dim)


def source_info_from_store(store, path: str, weight: float, *, hand_input: str = "gt",
                           features: dict | None = None) -> SourceInfo:
    """`features`: the cached-token record (`feature_arrays(...)["record"]`) when images are used."""
    from hope_data.shards import manifest_sha256 as manifest_file_sha256

    attrs, manifest = dict(store.attrs), store.manifest
    parts = manifest.get("parts", [manifest])
    labelled = any(p.get("counts", {}).get("vertex_frames_pressure_valid", 0) > 0 for p in parts)
    features = features or {}
    return SourceInfo(
        name=str(attrs.get("source", Path(str(path)).name)),
        path=str(path),
        weight=float(weight),
        pressure_unit=attrs.get("pressure_unit"),
        has_pressure=labelled,  # a contact-only store's unit does not matter
        schema_version=manifest.get("schema_version", attrs.get("schema_version")),
        manifest_sha256=manifest_file_sha256(path),
        hand_input=hand_input,
        mano_standin=bool(attrs.get("mano_standin", False)),
        backbone_id=features.get("backbone_id"),
        backbone_standin=bool(features.get("standin", False)),
        feature_precision=features.get("precision"),
        feature_channels=features.get("hidden_size"),
    )


def check_units(infos: list[SourceInfo], allow_mixed: bool) -> str | None:
    """The one pressure unit of the sources that carry pressure; refuse a silent mixture."""
    units = {i.pressure_unit for i in infos if i.has_pressure}
    if len(units) > 1 and not allow_mixed:
        listing = ", ".join(f"{i.path or i.name}={i.pressure_unit}" for i in infos if i.has_pressure)
        raise HopeError(
            f"data.stores: field 'pressure_unit' differs between sources ({listing}); "
            "convert to one unit or set data.allow_mixed_units=true"
        )
    return sorted(u for u in units if u)[0] if len(units) == 1 and None not in units else None


def check_features(infos: list[SourceInfo], patch_dim: int) -> None:
    """Cached tokens that one model can read: model.patch_dim channels, one precision in all sources."""
    for i in infos:
        if i.feature_channels is not None and i.feature_channels != patch_dim:
            raise HopeError(f"{i.path}: field 'features/{i.backbone_id}/patch_tokens' has {i.feature_channels} "
                            f"channels, model.patch_dim is {patch_dim}; set model.patch_dim={i.feature_channels}")
    precisions = {i.feature_precision for i in infos if i.feature_precision}
    if len(precisions) > 1:
        listing = ", ".join(f"{i.path}={i.feature_precision}" for i in infos if i.feature_precision)
        raise HopeError(f"data.stores: cached features differ in precision ({listing}); "
                        "extract one precision (hope-features extract --precision) for every store")


def _groups(store) -> list:
    """The zarr groups of a store (one per part of a multi-part dataset)."""
    parts = getattr(store, "parts", None)
    return [store.group] if parts is None else [p.group for p in parts]


def _lookup(group, path: str):
    try:
        return group[path]
    except KeyError:
        return None


def _left_model(store, hand_input: str) -> str:
    """The left model of the hand input: the store's own MANO, or an attached estimate set's."""
    if hand_input == "gt":
        return left_model_of(store.attrs, f"{store.path}: attribute 'mano_left_model'")
    record = store.manifest.get("estimates", {}).get(hand_input, {})
    return left_model_of(record if isinstance(record, dict) else {},
                         f"{store.path}: estimate set {hand_input!r} field 'mano_left_model'")


def hand_input_arrays(store, path: str, hand_input: str = "gt") -> dict[str, str]:
    """{schema MANO field: array path in frames.zarr} of the chosen hand input, checked.

    "gt" is the store's own mano_* arrays; any other name is `estimates/<name>/mano_*`, which must
    exist in every part and hold one row per frame of the store.
    """
    if hand_input == "gt":
        return {name: name for name in MANO_FIELDS}
    arrays = {name: f"estimates/{hand_input}/{name}" for name in MANO_FIELDS}
    parts = getattr(store, "parts", None) or [store]
    for part, group in zip(parts, _groups(store)):
        where = f"{getattr(part, 'path', path)}/frames.zarr"
        estimates = _lookup(group, "estimates")
        if estimates is None or hand_input not in estimates:
            have = sorted(estimates.group_keys()) if estimates is not None else []
            raise HopeError(f"{where}: field 'hand_input' names estimate set {hand_input!r}, which this store "
                            f"lacks (attached: {', '.join(have) or 'none'}; or 'gt'; add one with "
                            "hope-convert attach-mano --name)")
        frames = part.num_frames
        for name, array_path in arrays.items():
            array = _lookup(group, array_path)
            if array is None:
                raise HopeError(f"{where}/{array_path}: missing from estimate set {hand_input!r}")
            want = (frames, *group[name].shape[1:])
            if tuple(array.shape) != want:
                raise HopeError(f"{where}/{array_path}: has shape {tuple(array.shape)}, expected {want} "
                                f"(one row per frame of the store)")
    return arrays


def feature_arrays(store, backbone_id: str, path: str = "") -> dict | None:
    """{"arrays": {sample key: array path}, "record": {...}} of cached patch tokens, or None if absent."""
    tokens, scale = tokens_path(backbone_id), scale_path(backbone_id)
    groups = _groups(store)
    found = [_lookup(g, tokens) for g in groups]
    if any(a is None for a in found):
        return None
    precisions = {precision_of(a.dtype) for a in found}
    if len(precisions) > 1:
        raise HopeError(f"{path}: field '{tokens}' has different precisions in the parts ({', '.join(sorted(precisions))})")
    precision = precisions.pop()
    arrays = {TOKENS: tokens}
    if precision == "int8":
        if any(_lookup(g, scale) is None for g in groups):
            raise HopeError(f"{path}/frames.zarr/{scale}: missing; int8 '{tokens}' cannot be dequantised without it")
        arrays[SCALE] = scale
    record = dict(groups[0][f"features/{backbone_id}"].attrs.get("hope_features", {}))
    record.update(backbone_id=backbone_id, precision=precision, hidden_size=int(found[0].shape[-1]),
                  num_patches=int(found[0].shape[-2]), standin=bool(record.get("standin", False)))
    return {"arrays": arrays, "record": record}


def cover_windows(tracks, clip_len: int) -> list[tuple[int, int, int, int]]:
    """(track, start, length, first_new_frame) windows counting every frame exactly once.

    Non-overlapping windows of clip_len; the tail window is shifted back to end at the track's
    end and only its new frames count; a track shorter than clip_len is one shorter window.
    """
    out = []
    for t in tracks:
        if t.length <= clip_len:
            out.append((t.index, 0, t.length, 0))
            continue
        starts = list(range(0, t.length - clip_len + 1, clip_len))
        out += [(t.index, s, clip_len, 0) for s in starts]
        covered = starts[-1] + clip_len
        if covered < t.length:
            out.append((t.index, t.length - clip_len, clip_len, covered - (t.length - clip_len)))
    return out


def length_grouped_batches(lengths: list[int], batch_size: int) -> list[list[int]]:
    """Batches of indices whose clips have equal length (short tracks in evaluation)."""
    by_length: dict[int, list[int]] = {}
    for i, n in enumerate(lengths):
        by_length.setdefault(n, []).append(i)
    return [idx[k : k + batch_size] for _, idx in sorted(by_length.items()) for k in range(0, len(idx), batch_size)]


class _BlockCache:
    """Decoded blocks, least recently used evicted first, bounded in bytes."""

    def __init__(self, max_bytes: int):
        self.max_bytes, self.bytes = int(max_bytes), 0
        self.blocks: OrderedDict = OrderedDict()

    def get(self, key):
        block = self.blocks.get(key)
        if block is not None:
            self.blocks.move_to_end(key)
        return block

    def put(self, key, block: dict, nbytes: int) -> None:
        while self.blocks and self.bytes + nbytes > self.max_bytes:
            _, (_, old) = self.blocks.popitem(last=False)
            self.bytes -= old
        self.blocks[key] = (block, nbytes)
        self.bytes += nbytes


class StoreClips(Dataset):
    """Every window of T frames (step `stride`) of every track of one split of a zarr store.

    Windows are cut from blocks of `block_frames` (+ clip_len - 1) frames of one track, each read
    once into a per-process cache of `cache_mb`: a block is read whole the second time one of its
    windows is asked for (so random access costs what it did, one read per window, while a block's
    windows asked together, as in evaluation, cost one read), or at its first window once a
    MixtureSampler, which asks for a block's windows together, orders this dataset
    (`eager_blocks`). `block_frames=0` reads every window on its own.
    """

    def __init__(
        self,
        store_path: str | Path,
        *,
        clip_len: int = 10,
        stride: int = 5,
        split: str | None = None,
        use_rgb: bool = True,
        backbone_id: str = "dinov3-vitb16",
        decode_if_uncached: bool = False,
        source_index: int = 0,
        weight: float = 1.0,
        cover_all: bool = False,
        hand_input: str = "gt",
        block_frames: int = BLOCK_FRAMES,
        cache_mb: float = BLOCK_CACHE_MB,
        camera: bool = False,
        subset: str | None = None,
    ):
        """cover_all: every frame exactly once (evaluation), see `cover_windows`.
        hand_input: "gt" or an estimate set's name (see `hand_input_arrays`).
        camera: add `image_K` (model.vertex_pixel_sample; hope_model.image_intrinsics), the frame size read
        once per track from its first frame's JPEG header.
        subset: train on a named subset's frames only (hope_data.subsets; hope_model.subset_windows)."""
        from hope_data.store import open_store

        self.path = str(store_path)
        self.store = open_store(store_path)
        self.clip_len, self.source_index, self.use_rgb = clip_len, source_index, use_rgb
        self.hand_input = hand_input
        self.left_model = _left_model(self.store, hand_input)
        self.arrays = ({name: name for name in LABEL_FIELDS + ("timestamp_ns",)}
                       | hand_input_arrays(self.store, self.path, hand_input))
        self.features = feature_arrays(self.store, backbone_id, self.path) if use_rgb else None
        if use_rgb and self.features is None and not decode_if_uncached:
            raise HopeError(
                f"{self.path}: no cached 'features/{backbone_id}/patch_tokens' and no data.backbone_weights "
                "to compute them (run hope-features extract, or set model.use_rgb=false)"
            )
        if self.features is not None:
            self.arrays |= self.features["arrays"]
        self.camera, self.image_sizes = camera, {}
        if camera:
            self.arrays["camera_K"] = "camera_K"
        self.info = source_info_from_store(self.store, self.path, weight, hand_input=hand_input,
                                           features=self.features["record"] if self.features else None)
        self.tracks = [t for t in self.store.tracks if split is None or t.split == split]
        self.cover_all = cover_all
        self.windows = cover_windows(self.tracks, clip_len) if cover_all else [
            (t.index, s, clip_len, 0) for t in self.tracks for s in range(0, t.length - clip_len + 1, stride)
        ]
        self.subset = subset_windows(self, subset, stride) if subset is not None else None
        self.windows = self.subset.windows if self.subset else self.windows
        self.sides = {t.index: t.side for t in self.tracks}
        self.block_frames = int(block_frames)
        # The block of each window, for MixtureSampler's ordering (one group per window when unblocked).
        if self.block_frames > 0:
            self.window_groups = np.array([w[0] * (1 << 32) + w[1] // self.block_frames for w in self.windows],
                                          dtype=np.int64)
        else:
            self.window_groups = np.arange(len(self.windows), dtype=np.int64)
        group = _groups(self.store)[0]
        self.frame_bytes = sum(math.prod(group[p].shape[1:]) * group[p].dtype.itemsize for p in self.arrays.values())
        self.cache = _BlockCache(cache_mb * 2**20)
        # Blocks with one window read so far, as many as the cache holds: a block asked for twice
        # within that span is worth reading whole; under random access over many blocks it is not.
        self._touched: OrderedDict = OrderedDict()
        block_bytes = (self.block_frames + clip_len - 1) * self.frame_bytes
        self._touched_max = max(8, int(self.cache.max_bytes // max(block_bytes, 1)))
        self.reads = {"blocks": 0, "windows": 0}  # how windows were served (benchmarks, tests)
        self.eager_blocks = False

    def __len__(self) -> int:
        return len(self.windows)

    def clear_cache(self) -> None:
        """Forget every decoded block (frees the memory; the next epoch reads them again)."""
        self.cache = _BlockCache(self.cache.max_bytes)
        self._touched.clear()

    def _read(self, track: int, start: int, length: int) -> dict[str, np.ndarray]:
        from hope_data.checks import check_values

        first = self.store.tracks[track].start + start
        out = {key: self.store.read(array, first, first + length) for key, array in self.arrays.items()}
        # the store's value rules where data leaves it (a sound digest says nothing of NaN labels)
        check_values(out, f"{self.path} track {self.store.tracks[track].track_id}", start)
        return out

    def _frames(self, track: int, start: int, length: int) -> dict[str, np.ndarray]:
        """Frames start..start+length of a track, from a cached block when its windows come together."""
        if self.block_frames <= 0:
            self.reads["windows"] += 1
            return self._read(track, start, length)
        k = start // self.block_frames
        key = (track, k)
        cached = self.cache.get(key)
        if cached is None:
            lo = k * self.block_frames
            hi = min(self.store.tracks[track].length, lo + self.block_frames + self.clip_len - 1)
            nbytes = (hi - lo) * self.frame_bytes
            if (key not in self._touched and not self.eager_blocks) or nbytes > self.cache.max_bytes:
                self._touched[key] = None
                while len(self._touched) > self._touched_max:
                    self._touched.popitem(last=False)
                self.reads["windows"] += 1
                return self._read(track, start, length)
            self._touched.pop(key, None)
            self.reads["blocks"] += 1
            self.cache.put(key, self._read(track, lo, hi - lo), nbytes)
            cached = self.cache.get(key)
        block, offset = cached[0], start - k * self.block_frames
        return {name: array[offset : offset + length].copy() for name, array in block.items()}

    def contact_counts(self, chunk: int = 4096) -> dict:
        """model.contact_prior's start, over the frames training labels (under a subset, only its frames), read
        without the other arrays. Per vertex: "hits" (labelled in contact), "labelled" (Omega^c, frames with a
        hand input as in a sample); "frames" with a hand input and "tracks" counted."""
        hits, labelled, frames = np.zeros(778, dtype=np.int64), np.zeros(778, dtype=np.int64), 0
        tracks = [t for t in self.tracks if not self.subset or t.index in self.subset.selected]
        for track in tracks:
            for a in range(track.start, track.start + track.length, chunk):
                b = min(a + chunk, track.start + track.length)
                hand = self.store.read(self.arrays["mano_valid"], a, b).astype(bool)
                if self.subset:  # the subset's other frames are model input only, never a label
                    hand &= self.subset.selected[track.index][a - track.start : b - track.start]
                valid = self.store.read(self.arrays["contact_valid"], a, b).astype(bool) & hand[:, None]
                hits += (self.store.read(self.arrays["contact"], a, b).astype(bool) & valid).sum(0)
                labelled += valid.sum(0)
                frames += int(hand.sum())
        return {"hits": hits, "labelled": labelled, "frames": frames, "tracks": len(tracks)}

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        track_index, start, length, first_new = self.windows[i]
        clip, selected = self.subset.read(self, i) if self.subset else (self._frames(track_index, start, length), None)
        where = f"{self.path} track {self.store.tracks[track_index].track_id} frames {start}+{length}"
        if self.hand_input != "gt":
            where += f" (estimates/{self.hand_input})"
        sample = clip_to_sample(clip, side=self.sides[track_index], source_index=self.source_index, where=where,
                                left_model=self.left_model)
        sample["frame_mask"] = np.arange(length) >= first_new
        count_selected_labels(sample, selected)  # a subset's context frames: input only
        if self.cover_all:  # evaluation scores every labelled frame, also those the hand input misses
            sample["label_pressure_valid"] = np.asarray(clip["pressure_valid"], dtype=bool)
            sample["label_contact_valid"] = np.asarray(clip["contact_valid"], dtype=bool)
        sample["track_index"] = np.asarray(track_index, dtype=np.int64)  # lets evaluation find the camera
        sample["clip_start"] = np.asarray(start, dtype=np.int64)  # and the frames (measured pad maps)
        if self.camera:
            from hope_model.image_intrinsics import first_image_size, normalised_intrinsics

            size = self.image_sizes.get(track_index)
            if size is None:  # cached once found: a window whose frames hold no image does not decide the track
                first = self.store.tracks[track_index].start + start
                size = first_image_size(self.store.images(first, first + length), where)
                if size is not None:
                    self.image_sizes[track_index] = size
            sample["image_K"] = normalised_intrinsics(clip["camera_K"], size)
        if self.use_rgb:
            if self.features is not None:
                sample[TOKENS] = clip[TOKENS]
                if SCALE in clip:
                    sample[SCALE] = clip[SCALE]  # int8: dequantised on the device (prepare_batch)
            else:
                a = self.store.tracks[track_index].start + start
                jpegs = self.subset.images(self.store, a - start, i) if self.subset else self.store.images(a, a + length)
                sample["images"] = decode_frames(jpegs, where=where)
        return sample


class InMemoryClips(Dataset):
    """Samples already in clip_to_sample form (tests, the demo's generated world)."""

    def __init__(self, samples: list[dict], info: SourceInfo | None = None):
        self.samples = samples
        self.info = info or SourceInfo(name="in-memory", pressure_unit="kPa")

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> dict:
        return self.samples[i]


class StreamClips(IterableDataset):
    """Clips streamed from webdataset shards (hope_data.shards.ClipStream).

    With images (use_rgb) a clip brings the patch tokens of `backbone_id` packed into the shards
    (`hope-convert pack --features`) or, when the shards lack them and `decode_if_uncached`, its
    JPEG frames for the frozen backbone. Shards carry the store's own mano_* only, so the hand
    input is always "gt" here.
    """

    def __init__(self, sources, *, split=None, shuffle_buffer=256, use_rgb=True, source_index=0, weight=1.0, seed=0,
                 backbone_id: str = "dinov3-vitb16", decode_if_uncached: bool = False, hand_input: str = "gt",
                 camera: bool = False):
        from hope_data.shards import ClipStream, resolve_shards

        if hand_input != "gt":
            raise HopeError(f"{sources}: field 'hand_input' is {hand_input!r} but webdataset shards carry only the "
                            "store's own MANO (mano_*); read estimates from the zarr store (format: zarr)")
        feature = None
        if use_rgb:
            refs = resolve_shards(sources, split)
            if refs and all(backbone_id in r.spec.features for r in refs):
                feature = backbone_id
            elif not decode_if_uncached:
                raise HopeError(f"{sources}: the shards carry no 'patch_tokens' of {backbone_id!r} (pack them with "
                                f"hope-convert pack --features {backbone_id}) and no data.backbone_weights computes "
                                "them from the frames")
        self.stream = ClipStream(sources, split=split, shuffle_buffer=shuffle_buffer, decode_images=False, seed=seed,
                                 features=feature)
        self.use_rgb, self.source_index, self.camera = use_rgb, source_index, camera  # camera: as StoreClips'
        self.info = SourceInfo(name=str(sources), path=str(sources), weight=float(weight))
        if self.stream.shards:
            try:
                from hope_data.store import open_store

                store = open_store(sources)
                features = feature_arrays(store, backbone_id, str(sources)) if feature else None
                self.info = source_info_from_store(store, str(sources), weight,
                                                   features=features["record"] if features else None)
            except HopeError:
                pass  # shard folder without its store: unit comes from each clip's meta
        if feature:  # the packer may have quantised the store's tokens
            self.info.backbone_id, self.info.feature_precision = feature, self.stream.feature_precision

    def set_epoch(self, epoch: int) -> None:
        self.stream.set_epoch(epoch)

    def __iter__(self):
        for clip in self.stream:
            meta = clip.get("meta", {})
            where = f"{self.info.path}: clip {meta.get('track_id')}+{meta.get('start')}"
            unit = (meta.get("store") or {}).get("pressure_unit")
            if self.info.pressure_unit is None:
                self.info.pressure_unit = unit
            elif unit is not None and unit != self.info.pressure_unit and clip["pressure_valid"].any():
                raise HopeError(f"{where}: field 'pressure_unit' is {unit!r}, the stream's is {self.info.pressure_unit!r}")
            store_meta = meta.get("store") or {}
            sample = clip_to_sample(clip, side=meta.get("side", "right"), source_index=self.source_index, where=where,
                                    left_model=left_model_of(store_meta, f"{where}: field 'mano_left_model'"))
            if self.use_rgb:
                if self.stream.feature:
                    sample[TOKENS] = clip[TOKENS]
                    if SCALE in clip:
                        sample[SCALE] = clip[SCALE]  # int8: dequantised on the device (prepare_batch)
                else:
                    sample["images"] = decode_frames(clip["images"], where=where)
            if self.camera:
                from hope_model.image_intrinsics import first_image_size, normalised_intrinsics

                sample["image_K"] = normalised_intrinsics(clip["camera_K"], first_image_size(clip["images"], where))
            yield sample


class StreamMixture(IterableDataset):
    """Interleave several streams by weight (a new draw each epoch); ends when the first stream ends."""

    def __init__(self, streams, weights, seed=0):
        self.streams, self.seed, self.epoch = streams, seed, 0
        w = np.asarray(weights, dtype=np.float64)
        self.p = w / w.sum()

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __iter__(self):
        rng = np.random.default_rng([self.seed, self.epoch])
        iterators = [iter(s) for s in self.streams]
        while True:
            k = rng.choice(len(iterators), p=self.p)
            try:
                yield next(iterators[k])
            except StopIteration:
                return


def prepare_batch(batch: dict, *, poser: HandPoser | None, backbone=None, device="cpu", use_pose=True,
                  source_tokens: torch.Tensor | None = None) -> dict:
    """Collated numpy/tensor batch -> model inputs and labels on `device`.

    `source_tokens` (model.source_embedding): the model's source index of each dataset position
    (`batch["source"]`); one entry for a batch without a source (hope-predict)."""
    out = {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}
    if source_tokens is not None:
        tokens = source_tokens.to(device)
        out["source_token"] = tokens[out["source"]] if "source" in out else tokens[:1].expand(len(out["transl"]))
    if "verts_local" not in out and use_pose:
        if poser is None:
            raise HopeError("data.mano_dir: a MANO directory is needed to pose the hand vertices (the folder the "
                            "stores were converted with: data.mano_dir=DIR on the command line, or HOPE_MANO_DIR=DIR)")
        out["verts_local"] = poser(out["hand_pose"], out["betas"], out["is_left"], out.get("left_as_released"))
        out["rest_wrist"] = poser.rest_wrist(out["betas"], out["is_left"], out.get("left_as_released"))
    if SCALE in out:
        # int8 tokens travel as they are stored (half the bytes of float16) and are dequantised here,
        # on the device, by hope_data.features.dequantize's rule: q * scale per token.
        out[TOKENS] = out[TOKENS].float() * out.pop(SCALE).float().unsqueeze(-1)
    if "images" in out:
        if backbone is None:
            raise HopeError("data.backbone_weights: images need the frozen backbone (or cached patch tokens)")
        images = out.pop("images")
        b, t = images.shape[:2]
        out[TOKENS] = backbone.patch_tokens(images.reshape(b * t, *images.shape[2:])).reshape(b, t, -1, backbone.hidden_size)
    return out


def describe_sources(infos: list[SourceInfo]) -> list[dict]:
    return [json.loads(json.dumps(i.__dict__)) for i in infos]
