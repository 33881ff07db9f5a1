"""hope_data.checks: the shared raw-value checks every converter uses before values become labels."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hope_data import checks
from hope_data.errors import HopeError
from hope_data.store import Track


def _jpeg() -> bytes:
    img = (np.random.default_rng(0).random((48, 64, 3)) * 255).astype(np.uint8)
    return cv2.imencode(".jpg", img)[1].tobytes()


@pytest.mark.attack("JPEGs cut short, with their start marker gone, or with garbage after a valid start",
                    "check_jpeg names the reason (truncated / not a JPEG / does not decode); trailing padding "
                    "after the end marker is accepted")
def test_check_jpeg():
    good = _jpeg()
    assert checks.check_jpeg(good) is None
    assert checks.check_jpeg(good + b"\x00" * 40) is None  # padding after the end-of-image marker
    assert checks.check_jpeg(good[:-10]) == f"truncated JPEG (no FF D9 end-of-image marker, {len(good) - 10} bytes)"
    assert checks.check_jpeg(good[2:]) == "not a JPEG (no FF D8 start-of-image marker)"
    assert checks.check_jpeg(b"") == "not a JPEG (no FF D8 start-of-image marker)"
    assert checks.check_jpeg(b"\xff\xd8" + b"\x11" * 200 + b"\xff\xd9").startswith("JPEG does not decode (")


@pytest.mark.attack("JPEGs whose entropy-coded data is damaged with every marker intact: bytes flipped after the "
                    "start of scan, the middle half cut out, a run of zeros (OpenCV decodes each to a grey-filled "
                    "frame)",
                    "check_jpeg refuses each with libjpeg's warning; decode_jpeg_strict gives OpenCV's pixels for "
                    "an intact JPEG")
def test_check_jpeg_refuses_damaged_entropy_data():
    yy, xx = np.mgrid[0:240, 0:320]
    texture = np.stack([xx % 37 * 7, yy % 23 * 11, (xx + yy) % 51 * 5], axis=-1).astype(np.uint8)
    good = cv2.imencode(".jpg", texture, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
    sos, n = good.find(b"\xff\xda"), len(good)
    flipped = bytearray(good)
    flipped[sos + 40 : sos + 48] = bytes(b ^ 0x5A for b in flipped[sos + 40 : sos + 48])
    zeros = bytearray(good)
    zeros[n // 2 : n // 2 + 2000] = bytes(2000)
    damaged = {"flipped": bytes(flipped), "middle cut": good[: n // 4] + good[3 * n // 4 :], "zeros": bytes(zeros)}
    for name, data in damaged.items():
        assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) is not None, name  # the attack is real
        why = checks.check_jpeg(data)
        assert why is not None and why.startswith("JPEG does not decode (") and len(why) > 24, (name, why)
        assert checks.decode_jpeg_strict(data)[0] is None, name
    assert checks.check_jpeg(good) is None and checks.check_jpeg(good, expect_size=(320, 240)) is None
    assert checks.check_jpeg(good, expect_size=(240, 320)) == "JPEG is 320x240, expected 240x320"
    pixels, why = checks.decode_jpeg_strict(good)
    assert why == "" and np.array_equal(pixels, cv2.imdecode(np.frombuffer(good, np.uint8), cv2.IMREAD_COLOR))


def test_plausible_mano_and_rigid():
    n = 6
    go, hp, be, tr = np.zeros((n, 3)), np.zeros((n, 45)), np.zeros((n, 10)), np.tile([0, 0, 0.5], (n, 1))
    go[1, 0] = np.nan
    hp[2, 4] = 5 * np.pi  # a joint turned 2.5 times
    be[3, 0] = 25.0
    tr[4] = [0, 0, 11.0]  # 11 m from the camera
    tr[5] = [0, 0, 9.9]
    np.testing.assert_array_equal(checks.plausible_mano(go, hp, be, tr), [True, False, False, False, False, True])
    frames = Track.empty_labels(n)
    frames["mano_hand_pose"][:] = hp
    frames["mano_transl"][:] = tr
    frames["mano_global_orient"][:] = go
    frames["mano_betas"][:] = be
    np.testing.assert_array_equal(checks.finite_mano_mask(frames), [True, False, False, False, False, True])
    r = Rotation.from_rotvec(np.random.default_rng(1).normal(size=(5, 3))).as_matrix()
    t = np.zeros((5, 3))
    r[1] *= 2.0  # not a rotation
    r[2] = r[2] @ np.diag([1, 1, -1])  # a reflection
    r[3, 0, 0] = np.nan
    t[4] = [20.0, 0, 0]
    np.testing.assert_array_equal(checks.plausible_rigid(r, t), [True, False, False, False, False])


def test_masks_clear_labels_and_mano_consistently():
    n = 4
    frames = Track.empty_labels(n)
    for k in ("pressure_valid", "contact", "contact_valid", "mano_valid"):
        frames[k][:] = True
    frames["pressure"][:] = 2.0
    frames["object_distance_mm"][:] = 3.0
    frames["mano_transl"][:] = 0.4
    bad = np.array([False, True, False, True])
    checks.mask_frames(frames, bad)
    assert not frames["mano_valid"][bad].any() and frames["mano_valid"][~bad].all()
    assert np.all(frames["mano_transl"][bad] == 0) and np.all(frames["mano_transl"][~bad] == np.float32(0.4))
    for k in ("pressure_valid", "contact", "contact_valid"):
        assert not frames[k][bad].any() and frames[k][~bad].all()
    assert np.all(frames["pressure"][bad] == 0) and np.isnan(frames["object_distance_mm"][bad].astype(float)).all()
    assert np.all(frames["object_distance_mm"][~bad] == 3.0)


def test_unit_tracks_records_skipped_tracks(capsys):
    tracks = [Track("u/a", "train", "right", "a", "u", Track.empty_labels(1), [b""])]
    out = checks.unit_tracks("u", tracks, {"u/b": "b.jpg: truncated JPEG"})
    assert out[0].meta["skipped_tracks"] == {"u/b": "b.jpg: truncated JPEG"}
    assert "warning: u: track u/b skipped: b.jpg: truncated JPEG" in capsys.readouterr().err
    with pytest.raises(HopeError, match=r"^u: no track could be made \(u/b: b.jpg: truncated JPEG\)$"):
        checks.unit_tracks("u", [], {"u/b": "b.jpg: truncated JPEG"})
