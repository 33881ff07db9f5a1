"""Write synthetic sequences in ARCTIC's released layout (../shared/formats/arctic.md).

``arctic_data/data/``: ``raw_seqs/<sid>/<seq>.{mano,object,egocam.dist}.npy`` (world frame; MANO
pose relative to the mean pose, translation in metres; object ``[angle, axis-angle, trans_mm]``),
``meta/misc.json`` (world2cam / intris_mat per allocentric view, image sizes, a non-zero
``ioi_offset``; ``egocam.dist.npy`` carries the marker names as a list of str, as the real files do),
``meta/object_vtemplates/<obj>/`` (mesh.obj in mm, parts.json with the code's
convention: 0 = the articulated top, 1 = the rigid bottom; top.obj, bottom.obj),
``images/<sid>/<seq>/<view>/<n:05d>.jpg`` with ``n = row + ioi_offset`` (view 0 egocentric), and
``splits_json/protocol_p1.json`` / ``protocol_p2.json``. Awkward cases are extra copies of the first
sequence.

The egocentric camera has lens distortion, as the real head camera: ``egocam.dist.npy`` holds a
non-zero ``dist8`` (OpenCV order k1, k2, p1, p2, k3, k4, k5, k6, as ARCTIC's
``common/transforms.py`` applies it) and the view-0 images are the world's pinhole renders warped
through it, so a camera-frame point X lands at ``cv2.projectPoints(X, K, dist8)`` in the raw image.
With ``cropped_images=True`` the writer also writes ``cropped_images/``: view 0 the whole (distorted)
frame resized by ARCTIC's 0.3 (``scripts_data/crop_images.py``), allocentric views a 1000 x 1000
resize of a centred square (a stand-in box: the processed bboxes are not written).

Left hands are written as they are; ARCTIC's converter poses them with the left MANO model as
released (ARCTIC's own code does), which the world's ARCTIC plan names (`left_model()`): make them
with ``make_sequence(..., left_model=left_model())`` (``make_sequences("arctic", ...)`` does); a
left hand posed with another model is written with a warning (its labels would not match).
"""
from __future__ import annotations

import json
import warnings
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from hope_data.synth.dataset import SPLITS, SynthDataset, Video, camera_hand
from hope_data.synth.sequence import SynthHand, SynthSequence
from hope_data.synth.world import PRESS_GRASPS

# what this release's synthetic sequences look like (hope_data.synth.world.make_sequences cycles kinds and grasps;
# "left_model": the MANO left model the release's fits use, mano.LEFT_MODELS; "fixed" where absent)
PLAN = {"name": "arctic", "kinds": ("articulated_box",), "grasps": PRESS_GRASPS, "cameras": 2, "style": "ego+orbit",
        "left": 0.0, "left_model": "as-released", "two_hands": "odd"}

SUBJECTS = ["s01", "s02", "s04", "s05", "s06", "s07", "s08", "s09", "s10"]
OBJECTS = ["box", "laptop", "notebook", "ketchup", "mixer", "phone", "scissors", "waffleiron",
           "capsulemachine", "espressomachine", "microwave"]
VAL_SUBJECTS, TEST_SUBJECTS = ("s05",), ("s03",)
# the real egocam.dist.npy holds the head-mounted camera's marker *names* (a list of str) beside the
# numeric arrays; these names are made up, the type is the real one
EGO_MARKERS = ("ego_m1", "ego_m2", "ego_m3", "ego_m4")
# the head camera's lens (k1, k2, p1, p2, k3, k4, k5, k6): barrel distortion of a wide camera, a
# little tangential and rational part; made up, but of the real model and order. Over a 78-degree
# image the corners move by about a fifth of the half-diagonal, and the map stays one-to-one.
EGO_DIST8 = (-0.16, 0.025, 5e-4, -3e-4, -0.002, 0.015, 0.001, -0.0002)
EGO_CROP_SCALE = 0.3  # scripts_data/crop_images.py EGO_IMAGE_SCALE
ALLO_CROP_SIZE = 1000  # scripts_data/crop_images.py cap_dim
JPEG_QUALITY = 95


def _obj_text(vertices_mm: np.ndarray, faces: np.ndarray) -> str:
    lines = ["# synthetic ARCTIC template, millimetres"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices_mm]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    return "\n".join(lines) + "\n"


def _rot_z(angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros(np.shape(angle) + (3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1], out[..., 2, 2] = c, -s, s, c, 1.0
    return out


def object_arrays(seq: SynthSequence) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(object (F, 7), canonical vertices (V, 3) m, faces, parts (V,) 0/1) in ARCTIC's convention."""
    names = [p.name for p in seq.parts]
    bottom = seq.parts[names.index("bottom")] if "bottom" in names else seq.parts[0]
    top = seq.parts[names.index("top")] if "top" in names else None
    pose = np.asarray(bottom.part_to_world, np.float64)
    angle = np.zeros(seq.num_frames) if top is None else np.asarray(seq.articulation, np.float64)
    if top is not None:  # ARCTIC: top = pose @ rotation(angle * (0, 0, -1)) about the canonical origin
        expected = pose.copy()
        expected[:, :3, :3] = pose[:, :3, :3] @ _rot_z(-angle)
        if not np.allclose(expected, top.part_to_world, atol=1e-7):
            raise ValueError(f"{seq.sequence_id}: the top part does not articulate about the canonical -z axis")
    obj = np.concatenate([angle[:, None], Rotation.from_matrix(pose[:, :3, :3]).as_rotvec(),
                          pose[:, :3, 3] * 1000.0], axis=1)
    verts, faces, parts = [bottom.vertices], [bottom.faces], [np.ones(len(bottom.vertices), int)]
    if top is not None:
        verts.append(top.vertices)
        faces.append(top.faces + len(bottom.vertices))
        parts.append(np.zeros(len(top.vertices), int))
    return obj, np.concatenate(verts), np.concatenate(faces), np.concatenate(parts)


def _parked_hand(side: str, like: SynthHand, mean: np.ndarray) -> dict:
    """A hand that exists in the file but stays far from everything (the world has one hand)."""
    n = len(like.transl)
    return {"rot": np.zeros((n, 3)), "pose": np.broadcast_to(-mean, (n, 45)).copy(),
            "trans": np.tile([1.5, 1.5, 1.5] if side == "left" else [-1.5, 1.5, 1.5], (n, 1)),
            "shape": np.asarray(like.betas, np.float64).copy(), "fitting_err": np.full(n, 1e-3)}


def left_model() -> str:
    """The left MANO model ARCTIC's hands are posed with (hope_data.mano.LEFT_MODELS), as the world plans it."""
    return PLAN["left_model"]


def _warn_other_left_model(seq: SynthSequence, mano_dir) -> None:
    """Warn when a left hand's vertices are not left_model()'s posing of its parameters."""
    from hope_data.mano import get_layer, mano_vertices

    model = left_model()
    for hand in [seq.hand, *seq.other_hands]:
        if hand.side != "left":
            continue
        verts = mano_vertices(get_layer(mano_dir, "left", left_model=model), hand.global_orient[:1],
                              hand.hand_pose[:1], np.asarray(hand.betas)[None], hand.transl[:1])
        err = float(np.abs(verts - hand.vertices[:1]).max())
        if err > 1e-4:  # the two left models differ by millimetres; float32 rounding by microns
            warnings.warn(f"{seq.sequence_id}: the left hand is not posed with ARCTIC's {model!r} left MANO model "
                          f"({err * 1000:.2f} mm off); make it with make_sequence(..., left_model={model!r}) or "
                          "its labels will not match the converted hand", stacklevel=4)


def mano_dict(seq: SynthSequence, mano_dir, shape_per_frame: bool = False) -> dict:
    from hope_data.mano import load_mano_arrays

    hands = {h.side: h for h in [seq.hand, *seq.other_hands]}
    out = {}
    for side in ("right", "left"):
        mean = load_mano_arrays(mano_dir, side).hands_mean
        h = hands.get(side)
        if h is None:
            d = _parked_hand(side, seq.hand, mean)
        else:
            d = {"rot": np.asarray(h.global_orient, np.float64), "pose": np.asarray(h.hand_pose, np.float64) - mean,
                 "trans": np.asarray(h.transl, np.float64), "shape": np.asarray(h.betas, np.float64),
                 "fitting_err": np.full(len(h.transl), 1e-3)}
        if shape_per_frame:
            d["shape"] = np.tile(d["shape"], (len(d["rot"]), 1))
        out[side] = d
    return out


def _jpeg(cam, f: int) -> bytes:
    if cam.images:
        return cam.images[f]
    return cv2.imencode(".jpg", np.full((cam.height, cam.width, 3), 90, np.uint8))[1].tobytes()


def distortion_maps(K: np.ndarray, dist8, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(map_x, map_y) float32 (height, width): the pinhole-image pixel that each pixel of the distorted
    image shows, i.e. the inverse of the lens (cv2.undistortPoints, iterated to convergence), so that
    ``cv2.remap(pinhole, map_x, map_y)`` is the image the lens makes. Checked by projecting back."""
    K = np.asarray(K, np.float64)
    dist = np.asarray(dist8, np.float64)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel()], axis=1)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-6)
    ideal = cv2.undistortPoints(pix[:, None, :], K, dist, None, K, criteria=crit)[:, 0]
    # forward again through the lens model: the image rim (where the inverse is hardest) and a
    # sparse grid of distorted pixels must come back to themselves
    check = ((u % 7 == 0) & (v % 7 == 0)) | (u == 0) | (v == 0) | (u == width - 1) | (v == height - 1)
    idx = np.flatnonzero(check.ravel())
    ray = np.concatenate([(ideal[idx] - K[:2, 2]) / np.diag(K)[:2], np.ones((len(idx), 1))], axis=1)
    back = cv2.projectPoints(ray, np.zeros(3), np.zeros(3), K, dist)[0][:, 0]
    err = np.abs(back - pix[idx]).max()
    if not err < 1e-3:
        raise ValueError(f"distortion {list(dist)} cannot be inverted over a {width}x{height} image "
                         f"(round trip {err:.3g} px)")
    return (ideal[:, 0].reshape(height, width).astype(np.float32),
            ideal[:, 1].reshape(height, width).astype(np.float32))


def distort_jpeg(data: bytes, maps: tuple[np.ndarray, np.ndarray]) -> bytes:
    """A pinhole JPEG as the lens shows it (bilinear; black where the lens sees past the render)."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    out = cv2.remap(img, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])[1].tobytes()


def _crop_jpeg(data: bytes, view: int) -> bytes:
    """ARCTIC's cropped_images/ version of a frame: view 0 resized whole by 0.3 (int sizes, as the
    script's int(width * 0.3)); allocentric views a centred square resized to 1000 x 1000."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    h, w = img.shape[:2]
    if view == 0:
        out = cv2.resize(img, (int(w * EGO_CROP_SCALE), int(h * EGO_CROP_SCALE)), interpolation=cv2.INTER_AREA)
    else:
        side = min(w, h)
        x0, y0 = (w - side) // 2, (h - side) // 2
        out = cv2.resize(img[y0:y0 + side, x0:x0 + side], (ALLO_CROP_SIZE, ALLO_CROP_SIZE),
                         interpolation=cv2.INTER_LINEAR)
    return cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])[1].tobytes()


def write_sequence(data: Path, sid: str, seq_name: str, obj_name: str, seq: SynthSequence, mano_dir, *,
                   ioi_offset: int, images_before: int, shape_per_frame: bool, write_template: bool = True,
                   truncate_mano: bool = False, image_beyond: bool = False, ego_dist8=EGO_DIST8,
                   cropped_images: bool = False) -> None:
    raw = data / "raw_seqs" / sid
    raw.mkdir(parents=True, exist_ok=True)
    n = seq.num_frames
    obj, verts, faces, parts = object_arrays(seq)
    np.save(raw / f"{seq_name}.object.npy", obj)
    mano_path = raw / f"{seq_name}.mano.npy"
    _warn_other_left_model(seq, mano_dir)
    np.save(mano_path, mano_dict(seq, mano_dir, shape_per_frame))  # ARCTIC saves dicts: a pickled 0-d holder
    if truncate_mano:
        mano_path.write_bytes(mano_path.read_bytes()[: mano_path.stat().st_size // 2])
    ego = seq.cameras[0]
    w2e = np.asarray(ego.world_to_cam, np.float64)
    egocam = {"R_k_cam_np": np.tile(w2e[:3, :3], (n, 1, 1)), "T_k_cam_np": np.tile(w2e[:3, 3:4], (n, 1, 1)),
              "intrinsics": np.asarray(ego.K, np.float64), "dist8": np.asarray(ego_dist8, np.float64),
              "R0": np.eye(3), "T0": np.zeros(3),
              "ego_markers.ref": np.zeros((len(EGO_MARKERS), 3)), "ego_markers.label": list(EGO_MARKERS)}
    np.save(raw / f"{seq_name}.egocam.dist.npy", egocam)
    if write_template:
        tdir = data / "meta" / "object_vtemplates" / obj_name
        tdir.mkdir(parents=True, exist_ok=True)
        (tdir / "mesh.obj").write_text(_obj_text(verts * 1000.0, faces))
        (tdir / "parts.json").write_text(json.dumps([int(p) for p in parts]))
        for label, value in (("top", 0), ("bottom", 1)):
            keep = parts == value
            if keep.any():
                remap = np.cumsum(keep) - 1
                sub = faces[keep[faces].all(axis=1)]
                (tdir / f"{label}.obj").write_text(_obj_text(verts[keep] * 1000.0, remap[sub]))
    for view, cam in enumerate(seq.cameras):
        jpegs: dict[int, bytes] = {}  # frame -> the raw JPEG, made once
        maps = distortion_maps(cam.K, ego_dist8, cam.width, cam.height) if view == 0 and np.any(ego_dist8) else None

        def raw_jpeg(f: int) -> bytes:
            if f not in jpegs:
                jpegs[f] = _jpeg(cam, f) if maps is None else distort_jpeg(_jpeg(cam, f), maps)
            return jpegs[f]

        numbers = [(number, max(number - ioi_offset, 0))
                   for number in range(max(0, ioi_offset - images_before), n + ioi_offset)]
        if image_beyond and view == 0:
            numbers.append((n + ioi_offset, n - 1))
        for kind in ("images", "cropped_images") if cropped_images else ("images",):
            folder = data / kind / sid / seq_name / str(view)
            folder.mkdir(parents=True, exist_ok=True)
            for number, f in numbers:
                jpeg = raw_jpeg(f)
                (folder / f"{number:05d}.jpg").write_bytes(jpeg if kind == "images" else _crop_jpeg(jpeg, view))


def allocentric_cameras(seq: SynthSequence) -> dict:
    """The views after the egocentric one (misc.json's per-subject rig) and every view's image size."""
    return {"world2cam": [np.asarray(c.world_to_cam, np.float64) for c in seq.cameras[1:]],
            "K": [np.asarray(c.K, np.float64) for c in seq.cameras[1:]],
            "size": [[c.width, c.height] for c in seq.cameras]}


def subject_index(index: int) -> int:
    """SUBJECTS[subject_index(i)] is the subject sequence i is written as; sequences of one subject
    share its allocentric cameras, so the world makes them with make_sequence(rig_seed=this)."""
    return index % len(SUBJECTS)


def object_index(index: int) -> int:
    """OBJECTS[object_index(i)] is the object sequence i handles; sequences of one object share its
    template, so the world makes them with make_sequence(object_seed=this). (subject, object) pairs
    stay distinct for len(SUBJECTS) x len(OBJECTS) sequences."""
    return index % len(OBJECTS)


def _same_rig(cams: dict, subject: dict, views: int) -> bool:
    return all(np.allclose(cams["world2cam"][v], subject["world2cam"][v], atol=1e-9)
               and np.allclose(cams["K"][v], subject["intris_mat"][v], atol=1e-9)
               and list(cams["size"][v + 1]) == list(subject["image_size"][v + 1]) for v in range(views))


def write(out_dir, sequences: list[SynthSequence], *, mano_dir=None, ioi_offset: int = 3, images_before: int = 2,
          shape_per_frame: bool = False, missing_object_model: bool = False, truncated_mano: bool = False,
          image_beyond_annotations: bool = False, ego_dist8=EGO_DIST8, cropped_images: bool = False) -> list[dict]:
    """Write sequence i as subject SUBJECTS[subject_index(i)] with object OBJECTS[object_index(i)];
    returns one record per sequence. ``ego_dist8``: the head camera's lens (zeros: a pinhole camera,
    images as rendered); ``cropped_images``: also write ARCTIC's cropped_images/ tree."""
    from hope_data.synth.world import standin_dir

    mano_dir = Path(mano_dir) if mano_dir is not None else standin_dir()
    data = Path(out_dir) / "arctic_data" / "data"
    cases = [("", i) for i in range(len(sequences))]
    for flag, case in ((missing_object_model, "missing_object_model"), (truncated_mano, "truncated_mano"),
                       (image_beyond_annotations, "image_beyond_annotations")):
        if flag:
            cases.append((case, 0))
    if len(cases) > len(SUBJECTS) * len(OBJECTS):
        raise ValueError(f"{len(cases)} sequences; at most {len(SUBJECTS) * len(OBJECTS)} distinct (subject, object) pairs")
    if any(case and k >= len(OBJECTS) for k, (case, _) in enumerate(cases)):  # its object would have a template
        raise ValueError(f"{len(sequences)} sequences leave no object name of its own for a defect case; "
                         f"write at most {len(OBJECTS) - len(cases) + len(sequences)}")
    misc, records, templates = {}, [], {}
    for k, (case, index) in enumerate(cases):
        seq = sequences[index]
        if len(seq.cameras) > 9:
            raise ValueError(f"{seq.sequence_id}: {len(seq.cameras)} cameras, ARCTIC has 9 views")
        sid = SUBJECTS[subject_index(index)]
        obj_name = OBJECTS[object_index(k)]
        verts = object_arrays(seq)[1]
        known = templates.get(obj_name)
        if known is not None and not (known.shape == verts.shape and np.allclose(known, verts)):
            # meta/object_vtemplates holds one template per object: another shape would not be this object
            raise ValueError(f"{seq.sequence_id}: object {obj_name!r} has another shape than in an earlier sequence "
                             f"(one template per object); make an object's sequences with one object_seed (object_index)")
        templates.setdefault(obj_name, verts)
        cams = allocentric_cameras(seq)
        if sid in misc and not _same_rig(cams, misc[sid], len(seq.cameras) - 1):
            # the converter reads a subject's allocentric cameras from misc.json: another rig would
            # leave these images without the cameras that took them
            raise ValueError(f"{seq.sequence_id}: its allocentric cameras differ from subject {sid}'s (misc.json holds "
                             f"one rig per subject); make a subject's sequences with one rig_seed (subject_index)")
        seq_name = f"{obj_name}_{'grab' if seq.grasp in ('pinch', 'wrap') else 'use'}_0{1 + k % 9}"
        write_sequence(data, sid, seq_name, obj_name, seq, mano_dir, ioi_offset=ioi_offset,
                       images_before=images_before, shape_per_frame=shape_per_frame,
                       write_template=case != "missing_object_model", truncate_mano=case == "truncated_mano",
                       image_beyond=case == "image_beyond_annotations", ego_dist8=ego_dist8,
                       cropped_images=cropped_images)
        if sid not in misc:  # allocentric cameras are per subject; unused views get copies of view 1's
            w2c = (cams["world2cam"] or [np.eye(4)])
            K = (cams["K"] or [np.asarray(seq.cameras[0].K, np.float64)])
            sizes = cams["size"] + [cams["size"][-1]] * (9 - len(cams["size"]))
            misc[sid] = {"world2cam": [w2c[min(v, len(w2c) - 1)].tolist() for v in range(8)],
                         "intris_mat": [K[min(v, len(K) - 1)].tolist() for v in range(8)],
                         "image_size": sizes, "ioi_offset": int(ioi_offset), "gender": "female"}
        records.append({"unit": f"{sid}/{seq_name}", "index": index, "case": case, "object": obj_name,
                        "sequence_id": seq.sequence_id})
    (data / "meta").mkdir(parents=True, exist_ok=True)
    (data / "meta" / "misc.json").write_text(json.dumps(misc))
    units = [r["unit"] for r in records]
    lists = {"train": [u for u in units if u.split("/")[0] not in VAL_SUBJECTS + TEST_SUBJECTS],
             "val": [u for u in units if u.split("/")[0] in VAL_SUBJECTS],
             "test": [u for u in units if u.split("/")[0] in TEST_SUBJECTS]}
    (data / "splits_json").mkdir(parents=True, exist_ok=True)
    for protocol in ("p1", "p2"):
        (data / "splits_json" / f"protocol_{protocol}.json").write_text(json.dumps(lists))
    return records


def release_constraints(index: int, width: int = 640, height: int = 480) -> dict:
    """One allocentric rig per subject, one shape per object; left hands posed with the file as released."""
    return {"rig_seed": subject_index(index), "object_seed": object_index(index), "left_model": PLAN["left_model"]}


# ------------------------------------------------------------------------------------------------
# the dataset hope-synth writes: splits as the release states them, the videos that get estimates


def write_dataset(raw, seqs, splits, mano_dir, flags):
    """Write ``seqs`` as a dataset with the given splits, stated as the release states them; returns the
    dataset's description and the videos that get estimates."""

    records = write(raw, seqs, mano_dir=mano_dir, **flags)
    data = raw / "arctic_data" / "data"
    lists = {s: [] for s in SPLITS}
    for r in records:
        lists[splits[r["index"]]].append(r["unit"])
    for protocol in ("p1", "p2"):  # the release's own split files, rewritten with this dataset's units
        (data / "splits_json" / f"protocol_{protocol}.json").write_text(json.dumps(lists))
    misc = json.loads((data / "meta" / "misc.json").read_text())
    videos = []
    for r in records:
        seq = seqs[r["index"]]
        sid = r["unit"].split("/")[0]
        hands = {h.side: h for h in [seq.hand, *seq.other_hands]}
        for view, cam in enumerate(seq.cameras):
            if view == 0:  # egocentric: the sequence's own camera (egocam.dist.npy)
                w2c, K = cam.world_to_cam, cam.K
            else:  # allocentric: what misc.json says for the subject
                w2c, K = misc[sid]["world2cam"][view - 1], misc[sid]["intris_mat"][view - 1]
            for side in ("right", "left"):
                h = hands.get(side)
                if h is None:  # parked far away by the writer: an estimator never detects it
                    ch = camera_hand(seq.hand, w2c, mano_dir, PLAN["left_model"])
                    ch = replace(ch, side=side, present=np.zeros_like(ch.present), vertices=None)
                else:
                    ch = camera_hand(h, w2c, mano_dir, PLAN["left_model"])
                videos.append(Video(f"{r['unit']}/{view}/{side}", ch, np.asarray(K, np.float64), (cam.width, cam.height)))
    return SynthDataset("arctic", raw, mano_dir, {s: len(v) for s, v in lists.items()},
                        ["arctic", raw, "STORE", "--mano-dir", mano_dir], records=records), videos
