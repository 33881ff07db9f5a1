"""Every registered source's store (converters.registry.NAMES), written the bulk way, equals the plain
concatenation of its converter's tracks (labels, MANO, images, track table), and multi-track sources hold
each image once: one contract, run against every source.

The expected values are computed another way: each unit converted directly with the source's own
converter (the raw files come from the project's fixture writers), its tracks concatenated in unit
order -- exactly what the previous per-track writer appended. Each source needs a fixture builder
below (BUILDERS); a registered source without one fails the test.
"""
from __future__ import annotations

import numpy as np
import pytest
import zarr

from converters.conversion import run_conversion
from converters.registry import NAMES
from hope_data.errors import HopeError
from hope_data.schema import FRAME_FIELDS
from hope_data.store import _plain, open_store
from hope_data.validate import validate_store


def _opentouch(root, mano_dir):
    from converters.opentouch import synth as writer
    from converters.opentouch.convert import OpenTouchConverter

    seqs = [writer.press_sequence(mano_dir, frames=6, seed=i, seq_id=f"s{i}") for i in range(2)]
    info = writer.write(root, seqs, mano_dir=mano_dir, left_hand=True)
    return OpenTouchConverter(info["raw"], mano_dir=mano_dir, layout=info["layout"], subdiv_mesh=info["subdiv_mesh"])


def _pvdb(root, mano_dir):
    from tests.converters.pvdb.test_synth_writer_pvdb import pad_sequence, rect_map

    from converters.pvdb import synth as writer
    from converters.pvdb.convert import PVDBConverter

    seqs = [pad_sequence(mano_dir, frames=3, pressure=rect_map(3, (35, 70), (70, 115), 12.0), seq_id="flat"),
            pad_sequence(mano_dir, side="left", frames=3, tilt_deg=12.0, lift_m=0.002, seq_id="tilt")]
    records = writer.write(root, seqs, split="test")
    writer.write_camera_estimates(root / "estimates", [seqs[r["index"]] for r in records], fmt="hope",
                                  mano_dir=mano_dir, names=[r["name"] for r in records])
    return PVDBConverter(root, {"estimates": str(root / "estimates"), "estimates_format": "hope",
                                "mano_dir": str(mano_dir)})


def _dexycb(root, mano_dir):
    from converters.dexycb import synth as writer
    from converters.dexycb.convert import DexYCBConverter
    from hope_data.synth.world import make_sequence

    seqs = [make_sequence("box", "wrap", 4, 0, mano_dir, num_cameras=2, render=False,
                          camera_fovs=writer.CAMERA_FOVS_DEG),
            make_sequence("cylinder", "pinch", 4, 1, mano_dir, side="left", num_cameras=2, render=False,
                          camera_fovs=writer.CAMERA_FOVS_DEG, left_model="as-released")]
    writer.write(root, seqs, mano_dir=mano_dir)
    return DexYCBConverter(root, mano_dir)


def _arctic(root, mano_dir):
    from converters.arctic import synth as writer
    from converters.arctic.convert import ArcticConverter
    from hope_data.synth.world import make_sequence

    seq = make_sequence("articulated_box", "palm_press", 4, 4, mano_dir, num_cameras=2, camera_style="ego+orbit",
                        two_hands=True, width=64, height=48, left_model="as-released")
    writer.write(root, [seq], mano_dir=mano_dir)
    return ArcticConverter(root, mano_dir)


def _mow(root, mano_dir):
    from converters.mow import synth as writer
    from converters.mow.convert import MOWConverter
    from converters.synth_datasets import make_sequences

    writer.write(root, make_sequences("mow", 2, 1, 5, mano_dir, render=False, width=64, height=48), mano_dir=mano_dir)
    return MOWConverter(root, mano_dir)


def _contactpose(root, mano_dir):
    from converters.contactpose import synth as writer
    from converters.contactpose.convert import ContactPoseConverter
    from converters.synth_datasets import make_sequences

    # 16:9 like the Kinect sensor; the fits the writer wrote with the world's hand exactly (SYNTH_MANO_FITS)
    seqs = make_sequences("contactpose", 2, 12, 0, mano_dir, render=False, width=160, height=90, num_cameras=2)
    writer.write(root, seqs, mano_dir=mano_dir)
    return ContactPoseConverter(root, mano_dir, mano_fits=writer.SYNTH_MANO_FITS)


def _egopressure(root, mano_dir):
    from converters.egopressure import synth as writer
    from converters.egopressure.converter import EgoPressureConverter
    from converters.synth_datasets import make_sequences

    seqs = make_sequences("egopressure", 2, 8, 0, mano_dir, render=False, width=64, height=36, num_cameras=2)
    writer.write(root, seqs, mano_dir=mano_dir)
    return EgoPressureConverter(root, mano_dir, mano_uv=root / "mano_uv")


# source name -> (root, mano_dir) -> its converter on a small raw dataset the builder wrote under root
BUILDERS = {"opentouch": _opentouch, "pvdb": _pvdb, "dexycb": _dexycb, "arctic": _arctic, "mow": _mow,
            "contactpose": _contactpose, "egopressure": _egopressure}
# fixtures that show both hands in every view, one track per hand (the store holds half the image bytes)
HANDS_PER_VIEW = {"arctic": 2}


def _expected(conv):
    """Every unit converted directly, tracks in unit order; units the converter refuses are skipped."""
    tracks = []
    for unit in sorted(conv.units()):
        try:
            tracks += list(conv.convert_unit(unit))
        except HopeError:
            pass
    return tracks


def test_every_registered_source_has_a_fixture_builder():
    assert set(BUILDERS) == set(NAMES), f"no builder: {sorted(set(NAMES) - set(BUILDERS))}; " \
        f"not registered: {sorted(set(BUILDERS) - set(NAMES))}"


@pytest.fixture(scope="module", params=NAMES)
def converted(request, tmp_path_factory, mano_dir):
    if request.param not in BUILDERS:
        pytest.fail(f"{request.param}: a registered source without a fixture builder in BUILDERS")
    root = tmp_path_factory.mktemp(request.param)
    conv = BUILDERS[request.param](root / "raw", mano_dir)
    report = run_conversion(conv, root / "store", progress=False)
    return request.param, root / "store", _expected(conv), report


def test_store_equals_the_concatenated_tracks(converted):
    source, path, tracks, report = converted
    assert tracks and report.tracks == len(tracks)
    store = open_store(path)
    assert [(t.track_id, t.sequence, t.split, t.side, t.camera, t.meta) for t in store.tracks] == \
        [(t.track_id, t.sequence, t.split, t.side, t.camera, _plain(t.meta)) for t in tracks]
    lengths = [len(t.images) for t in tracks]
    assert [t.length for t in store.tracks] == lengths
    assert [t.start for t in store.tracks] == list(np.cumsum([0] + lengths[:-1]))
    g = zarr.open_group(path / "frames.zarr", mode="r")  # read with zarr alone, as a lab would
    for name in FRAME_FIELDS:
        np.testing.assert_array_equal(g[name][:], np.concatenate([t.frames[name] for t in tracks]),
                                      err_msg=f"{source} {name}")
    np.testing.assert_array_equal(g["track"][:], np.repeat(np.arange(len(tracks)), lengths))
    blob, spans = g["image_bytes"][:].tobytes(), g["image_span"][:]
    assert [blob[a:b] for a, b in spans] == [im for t in tracks for im in t.images]
    assert store.images(0, store.num_frames) == [im for t in tracks for im in t.images]
    assert validate_store(path) == []


def test_each_image_is_stored_once(converted):
    source, path, tracks, _ = converted
    store = open_store(path)
    spans = store.image_spans()
    frames = [im for t in tracks for im in t.images]
    by_unit: dict[str, set] = {}
    for t in tracks:
        by_unit.setdefault(t.sequence, set()).update(b for b in t.images if b)
    distinct = sum(len(v) for v in by_unit.values())
    assert store.manifest["counts"]["distinct_images"] == distinct
    used = {(a, b) for a, b in spans.tolist() if b > a}
    assert len(used) == distinct  # one span per distinct image of a unit, shared by every frame showing it
    assert sum(b - a for a, b in used) == sum(len(b) for v in by_unit.values() for b in v)
    # the hands of one view (tracks of the same sequence and camera) share its images: their spans are the same
    views: dict[tuple, list] = {}
    for t in store.tracks:
        views.setdefault((t.sequence, t.camera), []).append(t)
    for first, *others in views.values():
        for other in others:
            np.testing.assert_array_equal(spans[first.start:first.start + first.length],
                                          spans[other.start:other.start + other.length])
            assert store.track_frames(first.index, images=True)["images"] == \
                store.track_frames(other.index, images=True)["images"]
    if source in HANDS_PER_VIEW:  # the fixture shows every view with this many hands: that sharing is exercised
        assert {len(v) for v in views.values()} == {HANDS_PER_VIEW[source]}, sorted(views)
        assert sum(b - a for a, b in used) * HANDS_PER_VIEW[source] == sum(map(len, frames))
