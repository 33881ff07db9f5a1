"""Can the input pipeline feed the GPU? Bytes per clip, what the model consumes, what a loader core delivers.

Paper configuration: T = 10, stride 5, 196 patch tokens of 768 channels (DINOv3 ViT-B/16), batch 128.

1. Bytes per clip: labels, MANO input, features (float16; int8 + per-token scale), from the schema.
2. Model consumption: a VertexFormer training step measured on the device at hand (CUDA when there
   is one: batch 128, bf16; else CPU, batch 2, fp32) and, from `training_flops_per_clip`, the clips/s
   of one H100 SXM (989 dense bf16 TFLOP/s) at 5, 10 and 30 % utilisation.
3. Loader per core: one process (torch and OpenCV on one thread), CPU seconds of this process
   (zarr's I/O threads included), clips cut (or streamed) and collated into batches of 32, as a
   DataLoader worker does, page cache warm.
   zarr "per clip" is the old path (every window read on its own, features in 64-frame zstd chunks
   as the old extractor wrote them); "blocks" is StoreClips's block reads in MixtureSampler's order
   with the new uncompressed layout. Shards: ClipStream via StreamClips, with features when the
   packer can put them in. Read amplification: bytes decoded (whole chunks) / bytes of the clips.
4. Projection: loader cores one H100 needs = its clips/s / the loader's clips/s per core.
5. Feature precision: the int8 cache's size against float16, and a small synthetic training run
   (PVDB-layout world, stand-in backbone tokens, use_rgb) scored on its test split with each.
Figures from a shared machine are noisy; rerun quietly for the record.
"""
from __future__ import annotations

import inspect
import json
import math
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

H100_BF16_FLOPS = 989e12  # dense bf16, SXM
UTILISATIONS = (0.05, 0.10, 0.30)
HEADLINE_UTILISATION = 0.10
T, STRIDE, PATCHES, CHANNELS, BATCH = 10, 5, 196, 768, 128
ATTRS = {"source": "bench", "source_release": "synthetic", "pressure_unit": "kPa",
         "contact_rule": {"kind": "force", "threshold": 1.0, "unit": "kPa"}, "mano_origin": "ground_truth",
         "image_mode": "none", "licence": {"name": "benchmark data", "redistribution": "allowed"},
         "converter": {"name": "bench_loader", "version": "0", "arguments": {}}}
RAW, ZSTD = "bench-raw", "bench-zstd"  # feature sets: the new layout, the old extractor's layout


def bytes_per_clip() -> list[dict]:
    from hope_data.schema import FRAME_FIELDS
    from hope_model.data import LABEL_FIELDS, MANO_FIELDS

    def frame_bytes(names):
        return sum(math.prod(FRAME_FIELDS[n].tail_shape) * FRAME_FIELDS[n].dtype.itemsize for n in names)

    labels, mano = T * frame_bytes(LABEL_FIELDS), T * frame_bytes(MANO_FIELDS)
    fp16, int8 = T * PATCHES * CHANNELS * 2, T * PATCHES * (CHANNELS + 4)
    rows = [{"name": "clip_bytes_labels", "value": labels / 1e3, "unit": "kB"},
            {"name": "clip_bytes_mano", "value": mano / 1e3, "unit": "kB"},
            {"name": "clip_bytes_features_float16", "value": fp16 / 1e6, "unit": "MB"},
            {"name": "clip_bytes_features_int8", "value": int8 / 1e6, "unit": "MB", "reference": fp16 / 1e6,
             "ratio": int8 / fp16},
            {"name": "batch128_bytes_with_float16_features", "value": BATCH * (labels + mano + fp16) / 1e6,
             "unit": "MB"}]
    return rows


def model_rows(quick: bool) -> tuple[list[dict], dict]:
    import torch

    from hope_model.config import ModelConfig
    from hope_model.model import VertexFormer, training_flops_per_clip

    cfg = ModelConfig()  # the paper's d = 64, L = 2, 4 heads, images, pose, temporal
    cuda = torch.cuda.is_available()
    device = torch.device("cuda" if cuda else "cpu")
    batch = BATCH if cuda else 2
    model = VertexFormer(cfg).to(device)
    g = torch.Generator().manual_seed(0)
    inputs = {"verts_local": torch.randn(batch, T, 778, 3, generator=g) * 0.05,
              "global_orient": torch.randn(batch, T, 3, generator=g), "transl": torch.randn(batch, T, 3, generator=g),
              "patch_tokens": torch.randn(batch, T, PATCHES, CHANNELS, generator=g)}
    inputs = {k: v.to(device) for k, v in inputs.items()}
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)

    def step():
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=cuda):
            out = model(inputs)
        loss = out["pressure"].mean() + out["contact_logit"].square().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    step()
    steps = 2 if quick else 4
    if cuda:
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    if cuda:
        torch.cuda.synchronize()
    measured = batch * steps / (time.perf_counter() - t0)
    flops = 3 * training_flops_per_clip(cfg, T, PATCHES)
    tag = "cuda, batch 128, bf16" if cuda else f"cpu, batch {batch}, fp32, {torch.get_num_threads()} threads"
    rows = [{"name": f"model_train_clips_per_s [{tag}]", "value": measured, "unit": "clips/s"},
            {"name": "model_train_gflop_per_clip", "value": flops / 1e9, "unit": "GFLOP"}]
    gpu = {}
    for u in UTILISATIONS:
        gpu[u] = u * H100_BF16_FLOPS / flops
        rows.append({"name": f"h100_clips_per_s_at_{int(u * 100)}pct", "value": gpu[u], "unit": "clips/s",
                     "note": "projection from FLOPs"})
    return rows, gpu


def _write_store(path: Path, tracks: int, frames: int, seed: int = 0) -> None:
    from hope_data.store import StoreWriter, Track

    rng = np.random.default_rng(seed)
    writer = StoreWriter(path, ATTRS)
    for i in range(tracks):
        f = Track.empty_labels(frames)
        f["pressure_valid"][:, :300] = True
        f["pressure"][:, :300] = rng.random((frames, 300), dtype=np.float32) * 3
        f["contact_valid"][:, :300] = True
        f["contact"][:, :300] = f["pressure"][:, :300] > 1.0
        f["mano_valid"][:] = True
        f["mano_hand_pose"][:] = rng.normal(size=(frames, 45))
        f["mano_transl"][:] = [0, 0, 0.5]
        f["source_frame"][:] = np.arange(frames)
        writer.add_track(Track(f"t{i:04d}", "train", "right", "0", f"s{i:04d}", f, [b""] * frames))
    writer.mark_unit_done("all", tracks)
    writer.publish()


def _add_features(path: Path, backbone_id: str, precision: str, compressed: bool) -> None:
    """Random tokens of the paper's shape in the extractor's layout (or the old one: zstd, `compressed`)."""
    from hope_data.features import SCALE, TOKENS, quantize
    from hope_data.store import open_store, republish
    from hope_model.backbone import FEATURE_CHUNK_FRAMES

    n = open_store(path).num_frames
    rng = np.random.default_rng(1)

    def update(group, manifest):
        sub = group.require_group(f"features/{backbone_id}")
        kw = {} if compressed else {"compressors": None}  # zarr's default codec is zstd
        tokens = sub.create_array(TOKENS, shape=(n, PATCHES, CHANNELS), chunks=(FEATURE_CHUNK_FRAMES, PATCHES, CHANNELS),
                                  dtype="int8" if precision == "int8" else "float16", **kw)
        scale = sub.create_array(SCALE, shape=(n, PATCHES), chunks=(FEATURE_CHUNK_FRAMES, PATCHES), dtype="float32",
                                 **kw) if precision == "int8" else None
        for a in range(0, n, FEATURE_CHUNK_FRAMES):
            b = min(n, a + FEATURE_CHUNK_FRAMES)
            q = quantize(rng.normal(size=(b - a, PATCHES, CHANNELS)).astype(np.float32), precision)
            tokens[a:b] = q[TOKENS]
            if scale is not None:
                scale[a:b] = q[SCALE]
        sub.attrs["hope_features"] = {"backbone_id": backbone_id, "standin": False, "precision": precision}
        return {"change": f"bench features {backbone_id}"}

    republish(path, update)


class _ReadLog:
    """Logs a StoreClips's reads: bytes zarr decodes for them (whole chunks) against the bytes of the clips."""

    def __init__(self, clips):
        self.decoded = {"labels+mano": 0, "features": 0}
        self.used = {"labels+mano": 0, "features": 0}
        self.rows: dict[str, tuple] = {}  # array -> (kind, chunk frames, bytes per frame)
        group, read = clips.store.group, clips.store.read
        for name in clips.arrays.values():
            array = group[name]
            kind = "features" if name.startswith("features/") else "labels+mano"
            self.rows[name] = (kind, array.chunks[0], math.prod(array.shape[1:]) * array.dtype.itemsize)

        def logged(name, a, b):
            kind, chunk, row = self.rows[name]
            self.decoded[kind] += (((b - 1) // chunk) - (a // chunk) + 1) * chunk * row
            return read(name, a, b)

        self.restore = lambda: setattr(clips.store, "read", read)
        clips.store.read = logged

    def count(self, length: int) -> None:
        for kind, _, row in self.rows.values():
            self.used[kind] += length * row

    def amplification(self) -> dict:
        return {k: self.decoded[k] / self.used[k] for k in self.used if self.used[k]}


def _batches(clips, order, log=None):
    from torch.utils.data import default_collate

    for k in range(0, len(order), 32):
        samples = [clips[i] for i in order[k : k + 32]]
        default_collate(samples)
        if log is not None:
            for s in samples:
                log.count(len(s["mano_valid"]))
        yield len(samples)


def _loader_rate(clips, order_of, min_seconds: float) -> dict:
    """clips per CPU-second of this process (and per wall second), cutting and collating batches of 32;
    every epoch starts with an empty block cache, as an epoch over a paper-sized dataset does. One
    epoch with the reads logged gives the read amplification; the timed epochs run unlogged."""
    log = _ReadLog(clips)
    for _ in _batches(clips, order_of(clips), log):
        pass
    log.restore()
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    while time.perf_counter() - t0 < min_seconds:
        clips.clear_cache()
        n += sum(_batches(clips, order_of(clips)))
    return {"cpu": n / (time.process_time() - c0), "wall": n / (time.perf_counter() - t0),
            "amplification": log.amplification()}


def loader_rows(quick: bool) -> tuple[list[dict], dict]:
    import cv2
    import torch

    from hope_data.shards import pack_store
    from hope_model.data import MixtureSampler, StoreClips, StreamClips

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    tracks, frames = (4, 150) if quick else (12, 300)
    seconds = 1.0 if quick else 3.0
    rows, rates = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        store = Path(tmp) / "store"
        _write_store(store, tracks, frames)
        _add_features(store, RAW, "float16", compressed=False)
        _add_features(store, ZSTD, "float16", compressed=True)
        _add_features(store, "bench-int8", "int8", compressed=False)
        random_order = lambda c: np.random.default_rng(0).permutation(len(c))  # noqa: E731 - the old sampler's
        blocked_order = lambda c: MixtureSampler([c], [1.0], batch_size=BATCH).order()  # noqa: E731
        cases = [
            ("zarr_per_clip_labels_mano", dict(use_rgb=False, block_frames=0), random_order),
            ("zarr_blocks_labels_mano", dict(use_rgb=False), blocked_order),
            ("zarr_per_clip_features_float16_zstd", dict(backbone_id=ZSTD, block_frames=0), random_order),
            ("zarr_blocks_features_float16", dict(backbone_id=RAW), blocked_order),
            ("zarr_blocks_features_int8", dict(backbone_id="bench-int8"), blocked_order),
        ]
        for name, kwargs, order_of in cases:
            r = _loader_rate(StoreClips(store, clip_len=T, stride=STRIDE, **kwargs), order_of, seconds)
            rates[name] = r["cpu"]
            rows.append({"name": name, "value": r["cpu"], "unit": "clips/s/core", "wall_clips_per_s": r["wall"],
                         **{f"read_amplification_{k}": v for k, v in r["amplification"].items()}})
        base = rates["zarr_per_clip_labels_mano"]
        rows.append({"name": "zarr_blocks_vs_per_clip_labels_mano", "value": rates["zarr_blocks_labels_mano"] / base,
                     "unit": "x", "target": 10})
        rows.append({"name": "zarr_blocks_vs_per_clip_features", "unit": "x",
                     "value": rates["zarr_blocks_features_float16"] / rates["zarr_per_clip_features_float16_zstd"]})

        def stream_rate(**kwargs):
            """Like the zarr rows: samples collated into batches of 32, as a DataLoader worker does."""
            from torch.utils.data import default_collate

            stream = StreamClips(store, split="train", shuffle_buffer=0, **kwargs)
            for _ in stream:  # warm: imports, page cache
                pass
            n, t0, c0 = 0, time.perf_counter(), time.process_time()
            while time.perf_counter() - t0 < seconds:
                batch = []
                for sample in stream:
                    batch.append(sample)
                    if len(batch) == 32:
                        default_collate(batch)
                        n, batch = n + 32, []
                if batch:
                    default_collate(batch)
                    n += len(batch)
            return n / (time.process_time() - c0), n / (time.perf_counter() - t0)

        pack_store(store, clip_len=T, stride=STRIDE, progress=False)
        cpu, wall = stream_rate(use_rgb=False)
        rates["shards_labels_mano"] = cpu
        rows.append({"name": "shards_labels_mano", "value": cpu, "unit": "clips/s/core", "wall_clips_per_s": wall})
        if "features" in inspect.signature(pack_store).parameters:
            pack_store(store, clip_len=T, stride=STRIDE, progress=False, features=[RAW])
            cpu, wall = stream_rate(use_rgb=True, backbone_id=RAW)
            rates["shards_features_float16"] = cpu
            rows.append({"name": "shards_features_float16", "value": cpu, "unit": "clips/s/core", "target": 200,
                         "wall_clips_per_s": wall})
        else:
            rows.append({"name": "shards_features_float16", "value": None, "unit": "clips/s/core", "target": 200,
                         "note": "pack_store cannot put features into shards on this branch"})
    return rows, rates


def projection_rows(gpu: dict, rates: dict) -> list[dict]:
    rows = []
    for path in ("zarr_blocks_features_float16", "zarr_blocks_features_int8", "shards_features_float16"):
        if path not in rates:
            continue
        for u, clips_per_s in gpu.items():
            rows.append({"name": f"loader_cores_per_h100_{path}_at_{int(u * 100)}pct", "value": clips_per_s / rates[path],
                         "unit": "cores", **({"target": 8} if u == HEADLINE_UTILISATION else {})})
    return rows


def precision_rows(quick: bool) -> list[dict]:
    """int8 vs float16 stand-in features: size, and held-out metrics of the same small training run."""
    import shutil

    from hope_apps import demo
    from hope_data.standin import write_standin_mano
    from hope_data.store import open_store
    from hope_model.backbone import STANDIN_ID, extract_features
    from hope_model.config import config_from_dict
    from hope_model.evaluate import evaluate_checkpoint
    from hope_model.train import train

    config = demo.load_config()
    # use_rgb off: the store is built without features, which each precision below extracts into its own copy
    size = replace(config.sizes["full"], train_sequences=4 if quick else 12, test_sequences=2 if quick else 4,
                   frames=20 if quick else 30, cameras=1 if quick else 2, use_rgb=False, robustness=False,
                   predict_video=False, pictures=False)
    steps = 20 if quick else 300
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        write_standin_mano(root / "mano")
        result, _ = demo.build_source("pvdb", root, size, root / "mano", 0, demo.Timer(), config)
        if not result.ok:
            raise RuntimeError(f"synthetic PVDB store: {result.error}")
        sizes, metrics = {}, {}
        for precision in ("float16", "int8"):
            store = root / f"store_{precision}"
            shutil.copytree(result.store, store)
            shutil.rmtree(store / "wds", ignore_errors=True)
            t0 = time.perf_counter()
            extract_features(store, backbone_id=STANDIN_ID, precision=precision, progress=False)
            if precision == "float16":
                frames = open_store(store).num_frames
                rows.append({"name": "standin_extract_frames_per_s", "value": frames / (time.perf_counter() - t0),
                             "unit": "frames/s", "frames": frames, "note": "JPEG decode + descriptors + write, wall"})
            group = open_store(store).group[f"features/{STANDIN_ID}"]
            sizes[precision] = sum(group[k].nbytes for k in group.array_keys())
            cfg = config_from_dict({
                "model": {"dim": size.dim, "layers": 1, "heads": 2, "use_rgb": True, "patch_dim": 128,
                          "pressure_gate_shift": math.log(config.train.contact_pos_weight)},
                "data": {"stores": [{"path": str(store), "split": "train"}], "backbone_id": STANDIN_ID,
                         "mano_dir": str(root / "mano"), "clip_len": size.clip_len, "stride": size.stride},
                "train": {"batch_size": size.batch_size, "max_steps": steps, "epochs": 10_000, "device": "cpu",
                          "out": str(root / f"run_{precision}"), "progress": False, "seed": 0,
                          "contact_pos_weight": config.train.contact_pos_weight},
            })
            ckpt = train(cfg)["checkpoint"]
            scored = evaluate_checkpoint(ckpt, [store], split="test", mano_dir=root / "mano", robustness=False,
                                         baselines=False)
            metrics[precision] = scored["stores"][0]["results"]["vertexformer"]
        rows.append({"name": "standin_features_bytes_int8_vs_float16", "value": sizes["int8"] / sizes["float16"],
                     "unit": "x", "int8_mb": sizes["int8"] / 1e6, "float16_mb": sizes["float16"] / 1e6})
        for key in ("vertex_f1", "frame_f1", "mae_all", "mae_contact"):
            a, b = metrics["float16"].get(key), metrics["int8"].get(key)
            if a is None or b is None:
                continue
            rows.append({"name": f"heldout_{key}_int8", "value": b, "unit": "", "reference": a,
                         "note": f"float16 = reference; {steps} steps, PVDB-layout synthetic world, stand-in tokens"})
    return rows


def run(quick: bool) -> list[dict]:
    rows = bytes_per_clip()
    model, gpu = model_rows(quick)
    loader, rates = loader_rows(quick)
    rows += model + loader + projection_rows(gpu, rates) + precision_rows(quick)
    for row in rows:
        if isinstance(row.get("target"), (int, float)) and isinstance(row.get("value"), (int, float)) and "ratio" not in row:
            row["ratio"] = row["value"] / row["target"]
    return rows


if __name__ == "__main__":
    quick = "--quick" in sys.argv
    for row in run(quick):
        extra = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in row.items() if k not in ("name", "value", "unit")}
        value = "n/a" if row["value"] is None else f"{row['value']:.4g}"
        print(f"{row['name']:<58} {value:>10} {row['unit']:<13} {json.dumps(extra) if extra else ''}")
