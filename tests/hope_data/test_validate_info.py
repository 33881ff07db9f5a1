"""validate / info / mix: warnings that do not fail (stand-in hand, no hand inputs, skipped tracks),
defects that do (distances that do not re-threshold to the contact, undecodable images), and the
refusal to mix stand-in and MANO stores."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from converters.distance_contact import stored_distance
from converters.cli import main
from converters.conversion import Converter, run_conversion
from hope_data.errors import HopeError
from hope_data.info import info_text
from hope_data.mixture import load_mixture, write_mixture
from hope_data.store import Track, open_store
from hope_data.validate import validate_report, validate_store

THRESHOLD_MM = 10.0


def jpeg(value: int = 90) -> bytes:
    return cv2.imencode(".jpg", np.full((24, 32, 3), value, np.uint8))[1].tobytes()


class TinyConverter(Converter):
    """One unit, one track of `n` frames with distance labels from `distance_mm` (n, 778)."""

    name = "tiny"

    def __init__(self, raw, *, mano_dir=None, mano_standin=None, distance_mm=None, cast=None, images=None,
                 mano=True, meta=None):
        super().__init__(raw, {})
        if mano_dir is not None:
            self.mano_dir = str(mano_dir)  # run_conversion records mano_standin from these files
        self.mano_standin, self.distance_mm, self.cast, self.images = mano_standin, distance_mm, cast, images
        self.mano, self.meta = mano, meta or {}

    def store_attrs(self) -> dict:
        extra = {} if self.mano_standin is None else {"mano_standin": self.mano_standin}
        return {"source_release": "tiny-1", "pressure_unit": "kPa", "mano_origin": "ground_truth",
                "contact_rule": {"kind": "distance", "threshold_mm": THRESHOLD_MM, "comparison": "<"},
                "image_mode": "full", "licence": {"name": "test", "redistribution": "allowed"}, **extra}

    def units(self) -> list[str]:
        return ["u0"]

    def convert_unit(self, unit):
        d = self.distance_mm
        n = d.shape[0]
        f = Track.empty_labels(n)
        f["contact"] = d < THRESHOLD_MM  # the exact labels, from float64 distances
        f["contact_valid"][:] = True
        f["object_distance_mm"] = self.cast(d, f["contact"])
        f["mano_valid"][:] = self.mano
        f["source_frame"] = np.arange(n, dtype=np.int64)
        return [Track("t0", "train", "right", "cam", "s0", f, self.images or [jpeg()] * n, dict(self.meta))]


def near_threshold(n: int = 3) -> np.ndarray:
    """Distances (mm) with values within 0.005 mm below the threshold: float16 rounds some to 10.0."""
    rng = np.random.default_rng(0)
    d = rng.uniform(0, 50, (n, 778))
    d[:, :40] = THRESHOLD_MM - rng.uniform(0.0001, 0.005, (n, 40))
    return d


def exact(d, contact):
    return stored_distance(d, contact, THRESHOLD_MM)


def plain(d, contact):
    return d.astype(np.float16)


def tiny_store(tmp_path, name, **kw):
    kw.setdefault("distance_mm", near_threshold())
    kw.setdefault("cast", exact)
    run_conversion(TinyConverter(tmp_path, **kw), tmp_path / name, progress=False)
    return tmp_path / name


def test_stand_in_store_is_flagged_in_attrs_manifest_info_validate_and_mix(tmp_path, mano_dir, capsys):
    standin = tiny_store(tmp_path, "standin", mano_dir=mano_dir)
    store = open_store(standin)
    assert store.attrs["mano_standin"] is True and store.manifest["attrs"]["mano_standin"] is True
    assert "MANO files: GENERATED STAND-IN HAND, NOT MANO (mano_standin: true)" in info_text(standin)
    assert info_text(standin).count("STAND-IN") == 1  # said once, not again as a warning
    defects, warnings = validate_report(standin)
    assert defects == [] and any("generated STAND-IN hand" in w for w in warnings)
    main(["validate", str(standin)])  # warnings do not fail
    out = capsys.readouterr()
    assert f"warning: {standin}: made with the generated STAND-IN hand" in out.err and "valid (1 warning(s))" in out.out
    real = tiny_store(tmp_path, "mano", mano_standin=False)  # what a store from licensed MANO files records
    assert "MANO files: MANO (mano_standin: false)" in info_text(real)
    assert not any("STAND-IN" in w for w in validate_report(real)[1])
    with pytest.raises(HopeError, match=r"mixture: field 'mano_standin' differs: .*standin made with the generated "
                                        r"stand-in hand, .*mano with MANO"):
        write_mixture(tmp_path / "m.json", [str(standin), str(real)])
    assert not (tmp_path / "m.json").exists()
    none = tiny_store(tmp_path, "nomano")  # no MANO files used at all: no say in the mix
    mix = write_mixture(tmp_path / "ok.json", [str(standin), str(none)])
    assert [s["mano_standin"] for s in mix["stores"]] == [True, None]
    assert load_mixture(tmp_path / "ok.json")["stores"][0]["mano_standin"] is True


@pytest.mark.attack("a mixture file edited to list a stand-in store next to a MANO store",
                    "load_mixture refuses it naming the field mano_standin")
def test_edited_mixture_mixing_stand_in_and_mano_is_refused(tmp_path, mano_dir):
    import json

    standin, real = tiny_store(tmp_path, "a", mano_dir=mano_dir), tiny_store(tmp_path, "b", mano_standin=False)
    write_mixture(tmp_path / "m.json", [str(standin)])
    mix = json.loads((tmp_path / "m.json").read_text())
    other = write_mixture(tmp_path / "n.json", [str(real)])["stores"][0]
    mix["stores"] = [{**mix["stores"][0], "weight": 0.5}, {**other, "path": "b", "weight": 0.5}]
    (tmp_path / "m.json").write_text(json.dumps(mix))
    with pytest.raises(HopeError, match="field 'mano_standin' differs"):
        load_mixture(tmp_path / "m.json")


def test_store_without_hand_inputs_warns(tmp_path, capsys):
    bare = tiny_store(tmp_path, "bare", mano=False)
    defects, warnings = validate_report(bare)
    assert defects == [] and warnings == [f"{bare}: no frame has MANO hand inputs (frames_with_mano 0, no "
                                          f"estimates/ set): VertexFormer cannot train on it; convert again with "
                                          f"--estimates or --fit-keypoints (OpenTouch), or run hope-convert attach-mano"]
    assert f"warning: {warnings[0]}" in info_text(bare)
    assert validate_report(tiny_store(tmp_path, "hands"))[1] == []


@pytest.mark.attack("float16 distances cast plainly, so 9.996 mm is stored as 10.0 while the label says contact",
                    "validate reports field 'object_distance_mm' disagreeing with 'contact' on the exact count and "
                    "exits 1; stored_distance makes the same store valid")
def test_distances_that_do_not_rethreshold_are_a_defect(tmp_path, capsys):
    d = near_threshold()
    bad = tiny_store(tmp_path, "plain", distance_mm=d, cast=plain)
    expected = int(((d < THRESHOLD_MM) != (d.astype(np.float16).astype(np.float64) < THRESHOLD_MM)).sum())
    assert expected > 0
    defects = validate_store(bad)
    assert defects == [f"{bad}: field 'object_distance_mm' re-thresholded at the contact rule (< 10 mm) disagrees "
                       f"with field 'contact' on {expected} contact-valid vertex-frame(s) (first frame 0)"]
    with pytest.raises(SystemExit) as e:
        main(["validate", str(bad)])
    assert e.value.code == 1 and "disagrees with field 'contact'" in capsys.readouterr().err
    assert validate_store(tiny_store(tmp_path, "exact", distance_mm=d)) == []


@pytest.mark.attack("a store whose JPEG bytes were cut short / replaced by non-JPEG bytes (written past the converters)",
                    "validate decodes every image and reports each bad frame by index and reason (exit 1); "
                    "--skip-image-decode skips the decode and says so")
def test_undecodable_images_are_defects(tmp_path, capsys):
    good = jpeg()
    images = [good, good[: len(good) // 2], b"GIF89a not a jpeg", good]
    path = tiny_store(tmp_path, "img", distance_mm=near_threshold(4), images=images)
    defects = validate_store(path)
    assert defects == [f"{path}: image of frame 1: truncated JPEG (no FF D9 end-of-image marker, {len(good) // 2} "
                       f"bytes)", f"{path}: image of frame 2: not a JPEG (no FF D8 start-of-image marker)"]
    d, w = validate_report(path, decode_images=False)
    assert d == [] and w[-1] == f"{path}: images were not decoded (--skip-image-decode)"
    main(["validate", str(path), "--skip-image-decode"])
    assert "warning: " in capsys.readouterr().err
    empty = tiny_store(tmp_path, "noimg", distance_mm=near_threshold(2), images=[b"", good])
    assert validate_store(empty) == []  # a frame stored without an image is not a defect


def test_info_lists_dead_taxels_masked_frames_and_skipped_tracks(tmp_path):
    meta = {"dead_taxels": ["12-2", "15-4"], "masked_frames": {"mano": [1, 2], "object_pose": [0]},
            "skipped_tracks": {"s0/1/right": "x.jpg: truncated JPEG"}}
    path = tiny_store(tmp_path, "notes", meta=meta)
    text = info_text(path)
    assert "dead taxels (rule ?: see the converter):\n  12-2, 15-4: 1 track(s)" in text
    assert "frames masked for NaN/absurd raw values: mano 2, object_pose 1" in text
    assert "skipped tracks: 1\n  s0/1/right: x.jpg: truncated JPEG" in text
    assert f"warning: {path}: 1 track(s) were skipped during conversion (first s0/1/right: x.jpg: truncated JPEG)" in text


class PressureTiny(TinyConverter):
    """TinyConverter with pressure labels on the vertices of `pressure_valid` (778,), and the palm side recorded."""

    def __init__(self, raw, *, pressure_valid, record_palm=True, **kw):
        super().__init__(raw, **kw)
        self.pressure_valid, self.record_palm = pressure_valid, record_palm

    def store_attrs(self) -> dict:
        from hope_data.mano import load_mano_arrays, palm_side

        attrs = super().store_attrs()
        if self.record_palm:
            attrs["palm_side"] = {"right": palm_side(load_mano_arrays(self.mano_dir, "right")).record()}
        return attrs

    def convert_unit(self, unit):
        tracks = super().convert_unit(unit)
        for t in tracks:
            t.frames["pressure_valid"][:] = self.pressure_valid
            t.frames["pressure"][:, self.pressure_valid] = 2.0
        return tracks


def pressure_store(tmp_path, name, mano_dir, mask, **kw):
    run_conversion(PressureTiny(tmp_path, mano_dir=mano_dir, pressure_valid=mask, distance_mm=near_threshold(),
                                cast=exact, **kw), tmp_path / name, progress=False)
    return tmp_path / name


def test_validate_checks_the_palm_side_of_pressure_labels(tmp_path, mano_dir, mano_right, monkeypatch):
    from hope_data.mano import palm_side

    monkeypatch.delenv("HOPE_MANO_DIR", raising=False)
    palmar = palm_side(mano_right).palmar
    palm_store = pressure_store(tmp_path, "palm", mano_dir, palmar)
    assert validate_report(palm_store, mano_dir=mano_dir) == ([], [w for w in validate_report(palm_store)[1]
                                                                   if "not checked" not in w])
    assert f"palm side (from the MANO joints): right {palmar.sum()} palmar vertices, normal [" in info_text(palm_store)
    back = pressure_store(tmp_path, "back", mano_dir, ~palmar)
    defects, _ = validate_report(back, mano_dir=mano_dir)
    assert defects == [f"{back}: field 'pressure_valid': only 0.0 % of the right hand's pressure-valid vertex-frames lie "
                       f"on the palm side that {mano_dir / 'MANO_RIGHT.pkl'}'s joints give (at least 90 % expected): "
                       "labels on the back of the hand; convert again"]
    # 80 % on the palm is still too few
    mixed = palmar.copy()
    mixed[np.flatnonzero(~palmar)[: int(palmar.sum() / 4)]] = True
    assert "only 80.0 %" in validate_report(pressure_store(tmp_path, "mixed", mano_dir, mixed), mano_dir=mano_dir)[0][0]
    # HOPE_MANO_DIR serves as well; without any MANO folder the check is skipped, and says so
    monkeypatch.setenv("HOPE_MANO_DIR", str(mano_dir))
    assert len(validate_report(back)[0]) == 1
    monkeypatch.delenv("HOPE_MANO_DIR")
    defects, warnings = validate_report(back)
    assert defects == [] and any("palm side of the pressure labels was not checked" in w for w in warnings)


def test_pressure_store_without_the_joint_palm_rule_is_invalid(tmp_path, mano_dir, mano_right, monkeypatch):
    from hope_data.mano import palm_side

    monkeypatch.delenv("HOPE_MANO_DIR", raising=False)
    old = pressure_store(tmp_path, "old", mano_dir, palm_side(mano_right).palmar, record_palm=False)
    defects, _ = validate_report(old)
    assert len(defects) == 1 and "attribute 'palm_side' is missing or names no joint rule for the right hand" in defects[0]
    assert main_exit(["validate", str(old), "--mano-dir", str(mano_dir)]) == 1
    # a contact-only store needs no palm side
    assert validate_report(tiny_store(tmp_path, "contact_only", mano_dir=mano_dir))[0] == []


def main_exit(argv) -> int:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    return exc.value.code
