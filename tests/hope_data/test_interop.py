"""Packed stores open with the ecosystem's own readers, and give the same clips as ClipStream:
Hugging Face `datasets` (its webdataset builder, driven by the card's YAML), stock `webdataset`,
the README's PyTorch DataLoader example, and a static HTTP server without Range support; the Parquet
export for the Hub (`hope-convert export-hub`, tests/test_hub.py) holds the same frames, read by
`datasets` and by pandas."""
from __future__ import annotations

import glob
import re
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from hope_data.schema import FRAME_FIELDS
from hope_data.shards import ClipStream, pack_store, verify
from tests.hope_data.test_sharing import serve
from tests.hope_data.test_shards import _add_features
from tests.hope_data.test_store import write_store

CLIP = 5


@pytest.fixture(scope="module")
def packed(tmp_path_factory):
    """A store of three tracks (frames without images included) packed with float16 patch tokens."""
    root = tmp_path_factory.mktemp("interop")
    write_store(root / "s", [21, 17, 9], ["train", "test", "train"])
    tokens = np.random.default_rng(3).normal(size=(47, 3, 4)).astype(np.float16)
    _add_features(root / "s", "dino-test", tokens)
    pack_store(root / "s", clip_len=CLIP, stride=4, max_samples=2, features="dino-test")
    return root / "s"


def _by_clip(stream):
    return {(c["meta"]["track_index"], c["meta"]["start"]): c for c in stream}


def _assert_same(arrays: dict, images: list, meta: dict, clip: dict):
    """Members read by another library equal the clip ClipStream gave."""
    for name, spec in FRAME_FIELDS.items():
        np.testing.assert_array_equal(np.asarray(arrays[f"{name}.npy"], dtype=spec.dtype), clip[name], err_msg=name)
    np.testing.assert_array_equal(np.asarray(arrays["patch_tokens.dino-test.npy"], dtype=np.float16),
                                  clip["patch_tokens"])
    assert images == clip["images"] and meta == clip["meta"]


def test_hugging_face_datasets_reads_the_same_clips(packed, tmp_path, monkeypatch):
    import datasets

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    ds = datasets.load_dataset(str(packed), cache_dir=str(tmp_path / "hf"))  # the card's configs and columns
    assert sorted(ds) == ["test", "train"]
    for split in ds:
        want = _by_clip(ClipStream([packed], split=split))
        rows = ds[split]
        for i in range(CLIP):  # JPEG bytes as stored, not PIL images
            rows = rows.cast_column(f"frame_{i:02d}.jpg", datasets.Image(decode=False))
        assert len(rows) == len(want)
        for row in rows:
            meta = row["json"]
            clip = want.pop((meta["track_index"], meta["start"]))
            assert row["__key__"] == f"t{meta['track_index']:06d}_s{meta['start']:06d}"
            images = [b"" if row[f"frame_{i:02d}.jpg"] is None else row[f"frame_{i:02d}.jpg"]["bytes"]
                      for i in range(CLIP)]
            _assert_same(row, images, meta, clip)
        assert not want


def test_stock_webdataset_reads_the_same_clips(packed, monkeypatch):
    import webdataset as wds

    monkeypatch.setattr(wds.utils, "enforce_security", True)  # WDS_SECURE=1: no unpickling decoder
    urls = sorted(glob.glob(str(packed / "wds" / "*" / "*.tar")))
    want = _by_clip(ClipStream([packed]))
    for sample in wds.WebDataset(urls, shardshuffle=False, empty_check=False).decode():
        meta = sample["json"]
        clip = want.pop((meta["track_index"], meta["start"]))
        assert "camera_k.npy" in sample  # webdataset lowercases member names
        sample["camera_K.npy"] = sample.pop("camera_k.npy")
        _assert_same(sample, [sample.get(f"frame_{i:02d}.jpg", b"") for i in range(CLIP)], meta, clip)
    assert not want


@pytest.mark.filterwarnings("ignore:This DataLoader will create:UserWarning")  # 4 workers on a 2-core machine
def test_the_readme_dataloader_example_runs(packed):
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    code = next(b for b in re.findall(r"```python\n(.*?)```", readme, re.S) if "DataLoader(ClipStream" in b)
    assert len(code.strip().splitlines()) == 3
    scope: dict = {}
    exec(code.replace('"OUT"', repr(str(packed))), scope)
    want = _by_clip(ClipStream([packed], split="train"))
    seen = 0
    for batch in scope["loader"]:
        assert batch["pressure"].shape[1:] == (CLIP, 778)
        for b, (t, s) in enumerate(zip(batch["meta"]["track_index"].tolist(), batch["meta"]["start"].tolist())):
            np.testing.assert_array_equal(batch["pressure"][b].numpy(), want[(t, s)]["pressure"])
            np.testing.assert_array_equal(batch["patch_tokens"][b].numpy(), want[(t, s)]["patch_tokens"])
            seen += 1
    assert seen == len(want)


def test_a_static_server_without_range_support_serves_verify_and_streaming(packed):
    local = _by_clip(ClipStream([packed]))
    with serve(packed.parent) as url:
        shard = sorted(glob.glob(str(packed / "wds" / "test" / "*.tar")))[0]
        rel = Path(shard).relative_to(packed.parent).as_posix()
        request = urllib.request.Request(f"{url}/{rel}", headers={"Range": "bytes=0-9"})
        with urllib.request.urlopen(request) as r:  # the server ignores Range: 200 and the whole file
            assert r.status == 200 and len(r.read()) == Path(shard).stat().st_size
        assert verify(f"{url}/s") == []
        remote = _by_clip(ClipStream([f"{url}/s"]))
        assert sorted(remote) == sorted(local)
        for key, clip in remote.items():
            _assert_same({f"{k}.npy": clip[k] for k in FRAME_FIELDS} | {"patch_tokens.dino-test.npy":
                                                                         clip["patch_tokens"]},
                         clip["images"], clip["meta"], local[key])


def test_the_hub_export_holds_the_frames_of_every_clip(packed, tmp_path, monkeypatch):
    """The Parquet export of the packed store, read by `datasets` and by pandas, gives each clip's frames."""
    import datasets
    import pandas as pd

    from hope_data.hub import export_hub

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    record = export_hub(packed, tmp_path / "hub", progress=False)
    ds = datasets.load_dataset(str(tmp_path / "hub"), cache_dir=str(tmp_path / "hf"))
    for split in ds:
        rows = ds[split].cast_column("image", datasets.Image(decode=False))
        images = [b"" if im is None else im["bytes"] for im in rows["image"]]
        cols = rows.remove_columns("image").with_format("numpy")[:]
        frame = pd.concat([pd.read_parquet(tmp_path / "hub" / f) for f in record["splits"][split]["files"]],
                          ignore_index=True)
        assert list(frame.columns) == rows.column_names and len(frame) == len(images)
        at = {(int(t), int(f)): i for i, (t, f) in enumerate(zip(cols["track_index"], cols["frame_index"]))}
        clips = list(ClipStream([packed], split=split))
        assert clips
        for clip in clips:
            t, s = clip["meta"]["track_index"], clip["meta"]["start"]
            idx = [at[(t, s + k)] for k in range(CLIP)]
            for name, spec in FRAME_FIELDS.items():
                np.testing.assert_array_equal(np.asarray(cols[name][idx], spec.dtype), clip[name], err_msg=name)
                by_pandas = np.array([np.array(frame[name][i].tolist()) for i in idx], dtype=spec.dtype)
                np.testing.assert_array_equal(by_pandas, clip[name], err_msg=f"pandas: {name}")
            assert [images[i] for i in idx] == clip["images"]
