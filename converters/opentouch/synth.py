"""Write synthetic sequences in the OpenTouch release layout (shared/formats/opentouch.md, section 7).

Files written under OUT:
  data/<scene>.hdf5                          calibration/rgb, data/<clip>/..., transform_slam_to_rgb
  data/final_annotations/<scene>_merged.csv  one row per clip (clip_id = "scene::clip"); the second
                                             scene's table is TSV_SUBFOLDER/<scene>_merged.tsv, keyed
                                             by a `scene_clip` column ("scene_clip" values), which the
                                             official reader also finds (recursive, by extension)
  assets/handLayoutNewest_meshid.json        layout of the real schema, ids into the subdivided mesh
  assets/mano_right_neutral_subdiv.obj       the flat zero-shape template subdivided to the real file's
                                             density (about 13.6k vertices), vertices shuffled so
                                             subdivided id != MANO id
  assets/mano_right_neutral.obj              the template itself, MANO vertex order

Taxel readings from the world's truth: each subdivided vertex carries the barycentric
interpolation of the sequence's per-vertex pressure_kpa on its source triangle; a taxel reads the
mean over its listed subdivided vertices, p, and
    raw = round(rest * (1 - clip(p / p_max_kpa, 0, 1)))      rest = 3072 (one taxel rests at 2900)
so 3072 is unloaded and lower means more pressure, as on the glove. Erased cells and dead taxels
read 0 in every frame of every clip (a dead taxel is dead for the whole recording); the low-rest
taxel jitters by one count around 2900 (drift comes with ADC noise); `full_press_taxel` holds one
live taxel at raw 0 (full scale) through the first clip only: a press, not a dead taxel. The mean
over a taxel's listed vertices uses the same definition the converter reads.

Each sequence becomes one clip; sequences go round-robin to the scenes. The hand is written as the
right glove whatever its side (the release is right-handed); `left_hand=True` adds `left_*`
datasets carrying the same readings through the left glove's wiring `left_wiring` (the converter's
`--left-grid` conventions: "identity", the default, the layout's key r-c at cell [r, c]; or
"anti-transpose", key (15-c)-(15-r) at cell [r, c]).
"""
from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from converters.opentouch.release import GRID, LEFT_GRIDS, RAW_MAX
from converters.opentouch.synth_glove import (ERASED, ERASED_WITH_DUPLICATES, SUBDIV_MAX_EDGE,  # noqa: F401
                                              TAXEL_LIST_SIZES, exclusive_vertices, make_layout, raw_readings,
                                              subdivide_template, taxel_operator, valid_cells, write_obj)
from hope_data.errors import HopeError
from hope_data.synth.dataset import SPLITS, SynthDataset, Video, camera_hand
from hope_data.synth.sequence import SynthCamera, SynthHand, SynthSequence
from hope_data.synth.world import GRASPS

# what this release's synthetic sequences look like (hope_data.synth.world.make_sequences cycles kinds and grasps;
# "left_model": the MANO left model the release's fits use, mano.LEFT_MODELS; "fixed" where absent)
PLAN = {"name": "opentouch", "kinds": ("box", "cylinder", "sphere"), "grasps": GRASPS, "cameras": 1, "style": "ego",
        "left": 0.0}
# The newcomer's dataset is clean; the writer's awkward cases stay available as flags (--nan-landmark-frames ...).
CLEAN_FLAGS = dict(nan_landmark_frames=False, stale_landmark_frames=False, mismatched_lengths=False, dead_taxels=0,
                   low_rest_taxel=False, unlabelled_clip=False, timestamp_join_row=False)
FULL_SCALE_KPA = 30.0  # the synthetic glove's p_max_kpa: --kpa-scale 30 turns its relative pressure into kPa

STEP_NS = 33_333_333
LOW_REST_TAXEL = "12-5"  # rests at 2900, to exercise the baseline
LOW_REST = 2900.0
GRASP_ACTION = {"fingertip_press": ("pressing", "Tip Pinch"), "pinch": ("pinching", "Prismatic 2 Finger"),
                "wrap": ("grasping", "Medium Wrap"), "palm_press": ("pressing", "Palmar")}
LEFT_WIRINGS = tuple(LEFT_GRIDS)  # "identity", "anti-transpose": the converter's --left-grid conventions
TSV_SUBFOLDER = "tsv"
TSV_KEY = "scene_clip"  # a key column other than clip_id, holding "<scene>_<clip>" keys
CSV_COLUMNS = ["clip_id", "action", "grip_type", "object_name", "object_category", "environment", "description",
               "peak_idx", "onset_idx", "post_idx", "ts_start", "ts_end"]
# A scene file holds one calibration of the head camera (calibration/rgb), so every clip of a scene
# is recorded with it: world.release_constraints gives sequence i the field of view of scene
# i % len(SCENES), the writer's round-robin.
SCENES = ("fablab_ml_p1", "office_ml_p1")
SCENE_FOVS_DEG = (70.0, 66.0)
LAYOUT_NAME = "handLayoutNewest_meshid.json"
SUBDIV_NAME = "mano_right_neutral_subdiv.obj"


def press_sequence(mano_dir, frames: int = 12, seed: int = 0, seq_id: str = "toy", width: int = 160,
                   height: int = 120) -> SynthSequence:
    """A minimal in-memory sequence for tests and benchmarks (the full world is in hope_data.synth.world):
    a right hand 0.4 m in front of a camera, slowly curling, pressed by a moving palmar blob."""
    import torch

    from hope_data.mano import ManoLayer, load_mano_arrays, palm_side

    arrays = load_mano_arrays(mano_dir, "right")
    layer = ManoLayer(arrays)
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, frames)
    go = np.tile([0.2, 0.1, 0.0], (frames, 1)) + 0.05 * np.sin(2 * np.pi * t)[:, None]
    pose = rng.normal(0, 0.15, 45)[None] * (0.5 + 0.5 * np.sin(np.pi * t))[:, None]
    transl = np.tile([0.0, 0.0, 0.4], (frames, 1)) + 0.01 * t[:, None]
    betas = np.zeros(10)
    with torch.no_grad():
        out = layer(torch.tensor(go, dtype=torch.float32), torch.tensor(pose, dtype=torch.float32),
                    torch.zeros(frames, 10), torch.tensor(transl, dtype=torch.float32))
    palmar = palm_side(arrays).palmar
    pal = np.flatnonzero(palmar)
    centre = arrays.v_template[pal[rng.integers(len(pal))]]
    d2 = ((arrays.v_template - centre) ** 2).sum(1)
    amp = 25.0 * np.sin(np.pi * (0.1 + 0.8 * t))
    pressure = (amp[:, None] * np.exp(-d2 / (2 * 0.015 ** 2))[None] * palmar[None]).astype(np.float32)
    pressure[pressure < 0.2] = 0.0
    f = 0.9 * width
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    hand = SynthHand("right", betas, go, pose, transl, out.vertices.double().numpy(), out.joints.double().numpy(),
                     np.ones(frames, bool))
    return SynthSequence(seq_id, "pad", "palm_press", 30.0, hand, [], [SynthCamera("cam0", K, np.eye(4), width, height)],
                         contact=pressure > 0, pressure_kpa=pressure, distance_m=np.zeros_like(pressure))


# ---------------------------------------------------------------------------------------------- images

def _frame_jpegs(seq: SynthSequence, cam, K: np.ndarray, width: int, height: int) -> list[bytes]:
    """The camera's own JPEGs, which must match the scene's calibration (up to the rounding of the
    int64 principal point); a sequence made without images (render=False) gets grey frames with the
    projected joints drawn as white dots. Rendered frames of another camera are an error: written
    as dots they would silently hide the scene from anything trained on the images."""
    import cv2

    n = seq.num_frames
    if len(cam.images) == n:
        if (cam.width, cam.height) != (width, height) or not np.allclose(cam.K, K, atol=1.0):
            raise HopeError(f"opentouch writer: sequence {seq.sequence_id}: field 'camera_K' "
                            f"{np.round(cam.K, 2).tolist()} ({cam.width}x{cam.height}) differs from its scene's "
                            f"calibration/rgb {np.round(K, 2).tolist()} ({width}x{height}); make the sequences "
                            "with world.release_constraints('opentouch', i) (one head camera per scene)")
        return list(cam.images)
    out = []
    for t in range(n):
        img = np.full((height, width, 3), 90, np.uint8)
        j = seq.hand.joints[t]
        pc = j @ cam.world_to_cam[:3, :3].T + cam.world_to_cam[:3, 3]
        if np.all(pc[:, 2] > 0):
            uv = pc[:, :2] / pc[:, 2:] * np.diag(K)[:2] + K[:2, 2]
            for u, v in uv:
                cv2.circle(img, (int(round(u)), int(round(v))), 1, (255, 255, 255), -1)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
        out.append(buf.tobytes())
    return out


def _store_jpegs(group, name: str, jpegs: list[bytes], storage: str) -> None:
    import h5py

    if storage == "vlen_uint8":
        ds = group.create_dataset(name, (len(jpegs),), dtype=h5py.vlen_dtype(np.uint8))
        for i, b in enumerate(jpegs):
            ds[i] = np.frombuffer(b, np.uint8)
    elif storage == "opaque":
        # HDF5 variable-length strings cannot hold NUL bytes, so "bytes" storage is fixed-length
        # opaque elements padded with NULs (h5py returns numpy.void).
        width = max(len(b) for b in jpegs) if jpegs else 1
        group.create_dataset(name, data=np.array([b.ljust(width, b"\x00") for b in jpegs], dtype=f"V{width}"))
    else:
        raise ValueError(f"jpeg_storage {storage!r}: expected vlen_uint8 or opaque")


# ---------------------------------------------------------------------------------------------- write

def _axis_rotation(axis: int, angle: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    vec = np.zeros(3)
    vec[axis] = angle
    return Rotation.from_rotvec(vec).as_matrix()


@dataclass
class _Glove:
    """What every clip of one write reads through: the taxel averaging, each taxel's rest and quirks, the full
    scale, and the head camera's mount on the device."""

    taxel_avg: object  # (256, S) sparse: taxel_operator
    sub_bary: np.ndarray
    sub_src: np.ndarray
    rest: np.ndarray  # (256,) raw value at rest
    low: list[int]  # the low-rest taxel's cell (jitters per frame), if any
    dead: np.ndarray  # (256,) bool
    pressed: int  # full_press_taxel's cell, -1 without
    p_max_kpa: float
    t_device_camera: np.ndarray  # (4, 4)


@dataclass(frozen=True)
class _Quirks:
    """The awkward cases of one write, and the clips that carry them: (scene, index) in writing order."""

    flags: dict  # write's keyword flags (nan_landmark_frames, ..., jpeg_storage)
    first: tuple | None  # one image too many (mismatched_lengths), the full-press taxel
    second: tuple | None  # its row keyed to a merged scene, joined by timestamps (timestamp_join_row)
    third: tuple | None  # one landmark frame too few (mismatched_lengths)
    last: tuple | None  # the truncated JPEG, the clip without a row (unlabelled_clip)


def _write_assets(out: Path, arrays, seed: int):
    """The layout JSON and the meshes under OUT/assets: (layout path, subdivided mesh path, sub_bary, sub_src,
    ids per taxel cell, the taxel averaging operator)."""
    from hope_data.mano import palm_side

    v_t, faces = arrays.v_template, np.asarray(arrays.faces, np.int64)
    sub_v, sub_f, sub_bary, sub_src = subdivide_template(v_t, faces, seed=seed)
    palmar = palm_side(arrays).palmar
    sub_palmar = (palmar[sub_src] * sub_bary).sum(1) > 0.99  # all weight on palmar corners
    layout, ids_per_cell = make_layout(sub_v, sub_palmar, seed=seed)
    layout_path, subdiv_path = out / "assets" / LAYOUT_NAME, out / "assets" / SUBDIV_NAME
    layout_path.write_text(json.dumps(layout))
    write_obj(subdiv_path, sub_v, sub_f)
    write_obj(out / "assets" / "mano_right_neutral.obj", v_t, faces)
    return layout_path, subdiv_path, sub_bary, sub_src, ids_per_cell, taxel_operator(ids_per_cell, len(sub_v))


def _make_glove(ids_per_cell, sub_bary, sub_src, taxel_avg, rng, *, low_rest_taxel: bool, dead_taxels: int,
                full_press_taxel: bool, p_max_kpa: float) -> _Glove:
    live_cells = np.flatnonzero(valid_cells() & np.array([len(i) > 0 for i in ids_per_cell]))
    rest = np.full(GRID * GRID, RAW_MAX)
    low = []
    if low_rest_taxel:
        r, c = map(int, LOW_REST_TAXEL.split("-"))
        low = [r * GRID + c]
        rest[low] = LOW_REST
    dead = np.zeros(GRID * GRID, bool)
    if dead_taxels:
        # the first dead taxel alone covers some MANO vertices (so their validity depends on it)
        lone = exclusive_vertices(ids_per_cell, sub_bary, sub_src)
        alone = [c for c in live_cells if lone[c].size]
        dead[rng.choice(alone)] = True
        dead[rng.choice([c for c in live_cells if not dead[c]], size=dead_taxels - 1, replace=False)] = True
    pressed = int(rng.choice([c for c in live_cells if not dead[c] and c not in low and c // GRID >= 9])) \
        if full_press_taxel else -1
    t_device_camera = np.eye(4)
    t_device_camera[:3, :3] = _axis_rotation(2, np.pi / 2)  # Aria's RGB sensor is mounted rotated
    t_device_camera[:3, 3] = [0.01, -0.005, 0.002]
    return _Glove(taxel_avg, sub_bary, sub_src, rest, low, dead, pressed, p_max_kpa, t_device_camera)


def write(out_dir, sequences: list[SynthSequence], *, mano_dir=None,
          scenes: tuple[str, ...] = SCENES, jpeg_storage: str = "vlen_uint8",
          p_max_kpa: float = 30.0, image_size: tuple[int, int] | None = None, nan_landmark_frames: bool = True,
          stale_landmark_frames: bool = True, mismatched_lengths: bool = True, dead_taxels: int = 2,
          low_rest_taxel: bool = True, unlabelled_clip: bool = True, timestamp_join_row: bool = True,
          left_hand: bool = False, left_wiring: str = "identity", truncated_jpeg: bool = False,
          empty_clip: bool = False,
          write_labels_record: bool = True, full_press_taxel: bool = False, seed: int = 0) -> dict:
    """Write the sequences as OpenTouch raw files under out_dir; returns what was written (paths,
    per-clip awkward cases, and the taxel readings) so tests can check the converter against it."""
    from hope_data.mano import load_mano_arrays, resolve_mano_dir

    if left_wiring not in LEFT_WIRINGS:
        raise ValueError(f"left_wiring {left_wiring!r}: expected one of {', '.join(LEFT_WIRINGS)}")
    out = Path(out_dir)
    (out / "data" / "final_annotations").mkdir(parents=True, exist_ok=True)
    (out / "assets").mkdir(parents=True, exist_ok=True)
    if mano_dir is None:
        mano_dir = next((s.extra.get("mano_dir") for s in sequences if s.extra.get("mano_dir")), None)
    arrays = load_mano_arrays(resolve_mano_dir(mano_dir), "right")
    rng = np.random.default_rng(seed)
    layout_path, subdiv_path, sub_bary, sub_src, ids_per_cell, taxel_avg = _write_assets(out, arrays, seed)
    glove = _make_glove(ids_per_cell, sub_bary, sub_src, taxel_avg, rng, low_rest_taxel=low_rest_taxel,
                        dead_taxels=dead_taxels, full_press_taxel=full_press_taxel, p_max_kpa=p_max_kpa)

    info = {"raw": out, "layout": layout_path, "subdiv_mesh": subdiv_path, "scenes": {}, "clips": {},
            "dead_taxels": [f"{i // GRID}-{i % GRID}" for i in np.flatnonzero(glove.dead)],
            "full_press": None,
            "low_rest_taxel": LOW_REST_TAXEL if low_rest_taxel else None, "p_max_kpa": p_max_kpa,
            "sub_bary": sub_bary, "sub_src": sub_src, "ids_per_cell": ids_per_cell, "annotations": {},
            "left_wiring": left_wiring if left_hand else None}
    by_scene: dict[str, list[SynthSequence]] = {s: [] for s in scenes}
    for i, seq in enumerate(sequences):
        by_scene[scenes[i % len(scenes)]].append(seq)
    order = [(s, j) for s in scenes for j in range(len(by_scene[s]))]
    quirks = _Quirks(dict(nan_landmark_frames=nan_landmark_frames, stale_landmark_frames=stale_landmark_frames,
                          mismatched_lengths=mismatched_lengths, truncated_jpeg=truncated_jpeg,
                          unlabelled_clip=unlabelled_clip, timestamp_join_row=timestamp_join_row,
                          left_hand=left_hand, left_wiring=left_wiring, write_labels_record=write_labels_record,
                          jpeg_storage=jpeg_storage),
                     first=order[0] if order else None, second=order[1] if len(order) > 1 else None,
                     third=order[2] if len(order) > 2 else None, last=order[-1] if order else None)
    for si, scene in enumerate(scenes):
        rows = _write_scene(out, si, scene, by_scene[scene], glove, quirks, rng, image_size, empty_clip, info)
        _write_tables(out, si, scene, rows, info)
    return info


def _write_scene(out: Path, si: int, scene: str, seqs: list[SynthSequence], glove: _Glove, quirks: _Quirks, rng,
                 image_size, empty_clip: bool, info: dict) -> list[dict]:
    """One scene's HDF5 file (its head camera's calibration, one clip per sequence); returns its annotation rows."""
    import h5py

    info["scenes"][scene] = []
    rows = []
    cam0 = seqs[0].cameras[0] if seqs else None
    width, height = image_size or ((cam0.width, cam0.height) if cam0 else (64, 48))
    with h5py.File(out / "data" / f"{scene}.hdf5", "w") as f:
        rgb = f.create_group("calibration/rgb")
        k0 = cam0.K * [[width / cam0.width], [height / cam0.height], [1]] if cam0 else np.diag([60.0, 60, 1])
        focal = float(k0[0, 0])
        rgb.create_dataset("focal_length", data=np.float64(focal))
        rgb.create_dataset("principal_point", data=np.round(k0[:2, 2]).astype(np.int64))
        rgb.create_dataset("image_size", data=np.array([width, height], np.int64))
        rgb.create_dataset("T_device_camera", data=glove.t_device_camera)
        f.create_dataset("transform_slam_to_rgb", data=np.linalg.inv(glove.t_device_camera))
        data = f.create_group("data")
        k_int = np.array([[focal, 0, round(k0[0, 2])], [0, focal, round(k0[1, 2])], [0, 0, 1]], float)
        for j, seq in enumerate(seqs):
            clip = f"demo_{j:02d}" if si == 0 else f"demo_{j:03d}"
            info["scenes"][scene].append(clip)
            _write_clip(data.create_group(clip), si, f"{scene}::{clip}", j, seq, glove, quirks, rng, k_int,
                        (width, height), info, rows)
        if empty_clip and si == 0:
            _write_empty_clip(data.create_group(f"demo_{len(seqs):02d}"))
            info["empty_clip"] = f"{scene}::demo_{len(seqs):02d}"
    return rows


def _clip_readings(seq: SynthSequence, glove: _Glove, rng, first: bool, key: str, info: dict):
    """(raw (n, 16, 16), rest (n, 256)) of one clip; the full-press taxel reads 0 through the first clip."""
    n = seq.num_frames
    rest_t = np.repeat(glove.rest[None], n, 0)
    for cell in glove.low:
        rest_t[:, cell] += rng.integers(-1, 2, n)
    raw = raw_readings(seq.pressure_kpa.astype(np.float64), glove.taxel_avg, glove.sub_bary, glove.sub_src,
                       p_max_kpa=glove.p_max_kpa, rest=rest_t, dead=glove.dead)
    if glove.pressed >= 0 and first:
        raw.reshape(n, -1)[:, glove.pressed] = 0.0  # full scale through the whole clip
        info["full_press"] = {"clip": key, "taxel": f"{glove.pressed // GRID}-{glove.pressed % GRID}"}
    return raw, rest_t


def _clip_landmarks(seq: SynthSequence, flags: dict, clip_info: dict) -> np.ndarray:
    """The hand's 21 joints as landmarks: NaN where the hand is absent, and the NaN / stale frames of the flags."""
    n = seq.num_frames
    lm = seq.hand.joints.astype(np.float64).copy()
    lm[~seq.hand.present] = np.nan
    if flags["nan_landmark_frames"] and n >= 4:
        lm[n // 2] = np.nan
    if flags["stale_landmark_frames"] and n >= 4:
        lm[n // 3 + 1] = lm[n // 3]
    clip_info["nan_frames"] = np.flatnonzero(~np.isfinite(lm).all(axis=(1, 2))).tolist()
    fin = np.isfinite(lm).all(axis=(1, 2))
    clip_info["stale_frames"] = [t for t in range(1, n) if fin[t] and np.array_equal(lm[t], lm[t - 1])]
    return lm


def _write_clip(g, si: int, key: str, j: int, seq: SynthSequence, glove: _Glove, quirks: _Quirks, rng, k_int,
                size: tuple[int, int], info: dict, rows: list[dict]) -> None:
    """Clip j (`key`: "scene::clip") of scene si: its datasets under `g`, what it holds in info["clips"], its
    annotation row in `rows`."""
    scene = key.partition("::")[0]
    flags, here = quirks.flags, (scene, j)
    n = seq.num_frames
    cam = seq.cameras[0]
    world_to_cam = cam.world_to_cam
    # p_cam = T_dc . inv(P) . p_world must equal world_to_cam . p_world
    pose = np.linalg.inv(world_to_cam) @ glove.t_device_camera
    raw, rest_t = _clip_readings(seq, glove, rng, here == quirks.first, key, info)
    clip_info = {"sequence_id": seq.sequence_id, "frames": n, "raw": raw, "rest": rest_t, "nan_frames": [],
                 "stale_frames": [], "lengths": {}, "truncated_frame": None, "label": "scene::clip"}
    lm = _clip_landmarks(seq, flags, clip_info)
    jpegs = _frame_jpegs(seq, cam, k_int, *size)
    lengths = {k: n for k in ("timestamps", "rgb_images_jpeg", "right_pressure", "right_hand_landmarks",
                              "right_wrist_pos", "right_palm_pos", "camera_poses")}
    if flags["mismatched_lengths"] and here == quirks.first:
        lengths["rgb_images_jpeg"] = n + 1
        jpegs = jpegs + [jpegs[-1]]
    if flags["mismatched_lengths"] and here == quirks.third:
        lengths["right_hand_landmarks"] = n - 1
    if flags["truncated_jpeg"] and here == quirks.last:
        clip_info["truncated_frame"] = n // 2
        jpegs[n // 2] = jpegs[n // 2][: len(jpegs[n // 2]) // 2]
    clip_info["lengths"] = lengths
    t0 = int(1.2e12) + si * 10**12 + j * 20 * 10**9
    ts = t0 + np.arange(lengths["timestamps"], dtype=np.int64) * STEP_NS
    _write_clip_datasets(g, flags, ts, jpegs, raw, lm, pose, lengths)
    clip_info["world_to_cam"] = world_to_cam
    clip_info["K"] = k_int
    row = _annotation_row(seq, key, scene, ts, t0)
    if flags["unlabelled_clip"] and here == quirks.last:
        clip_info["label"] = None
    elif flags["timestamp_join_row"] and here == quirks.second:
        row["clip_id"] = f"{scene}_p3_p4_merged_by_ts::demo_{j + 7:02d}"
        row["ts_start"], row["ts_end"] = int(ts[1]), int(ts[-2])
        clip_info["label"] = "timestamp"
        rows.append(row)
    else:
        rows.append(row)
    info["clips"][key] = clip_info


def _write_clip_datasets(g, flags: dict, ts, jpegs, raw, lm, pose, lengths: dict) -> None:
    """A clip's datasets, each cut to its length in `lengths` (and the left glove's, with left_hand)."""
    g.create_dataset("timestamps", data=ts)
    _store_jpegs(g, "rgb_images_jpeg", jpegs[: lengths["rgb_images_jpeg"]], flags["jpeg_storage"])
    g.create_dataset("right_pressure", data=raw[: lengths["right_pressure"]])
    g.create_dataset("right_hand_landmarks", data=lm[: lengths["right_hand_landmarks"]])
    g.create_dataset("right_wrist_pos", data=lm[: lengths["right_wrist_pos"], 0])
    g.create_dataset("right_palm_pos", data=0.5 * (lm[: lengths["right_palm_pos"], 0]
                                                   + lm[: lengths["right_palm_pos"], 9]))
    g.create_dataset("camera_poses", data=np.repeat(pose[None], lengths["camera_poses"], 0))
    if flags["write_labels_record"]:
        rec = np.zeros(1, dtype=[("low_light", "u1"), ("hand_out_of_frame", "u1")])
        g.create_dataset("labels", data=rec)
    if flags["left_hand"]:
        m = min(lengths["right_pressure"], lengths["right_hand_landmarks"])
        left = left_glove_grid(raw[:m], flags["left_wiring"])
        mirror = lm[:m] * [-1, 1, 1]
        g.create_dataset("left_pressure", data=np.ascontiguousarray(left))
        g.create_dataset("left_hand_landmarks", data=mirror)
        g.create_dataset("left_wrist_pos", data=mirror[:, 0])
        g.create_dataset("left_palm_pos", data=0.5 * (mirror[:, 0] + mirror[:, 9]))


def _annotation_row(seq: SynthSequence, key: str, scene: str, ts: np.ndarray, t0: int) -> dict:
    n = seq.num_frames
    total = seq.pressure_kpa.sum(1)
    peak = int(np.argmax(total)) if n else 0
    action, grip = GRASP_ACTION.get(seq.grasp, ("touching", "Unknown"))
    return {"clip_id": key, "action": action, "grip_type": grip, "object_name": seq.kind,
            "object_category": "synthetic", "environment": scene.split("_")[0],
            "description": f"synthetic {seq.grasp}, on a {seq.kind}", "peak_idx": peak,
            "onset_idx": max(peak - 5, 0), "post_idx": min(peak + 5, max(n - 1, 0)),
            "ts_start": int(ts[0]) if ts.size else t0, "ts_end": int(ts[-1]) if ts.size else t0}


def _write_tables(out: Path, si: int, scene: str, rows: list[dict], info: dict) -> None:
    """The scene's annotation table (the second scene's as TSV in a subfolder, keyed by scene_clip) and the rows
    keyed to a merged scene in a table of their own."""
    own = [r for r in rows if r["clip_id"].startswith(scene + "::")]
    ann = out / "data" / "final_annotations"
    if si == 1:  # a tab-separated table in a subfolder, keyed by scene_clip ("<scene>_<clip>")
        path = ann / TSV_SUBFOLDER / f"{scene}_merged.tsv"
        path.parent.mkdir(exist_ok=True)
        keyed = [{TSV_KEY: r["clip_id"].replace("::", "_"), **{k: v for k, v in r.items() if k != "clip_id"}}
                 for r in own]
        _write_csv(path, keyed, columns=[TSV_KEY, *CSV_COLUMNS[1:]], delimiter="\t")
        info["annotations"][scene] = {"path": path, "key_column": TSV_KEY}
    else:
        path = ann / f"{scene}_merged.csv"
        _write_csv(path, own)
        info["annotations"][scene] = {"path": path, "key_column": "clip_id"}
    merged = [r for r in rows if not r["clip_id"].startswith(scene + "::")]
    if merged:
        _write_csv(out / "data" / "final_annotations" / f"{scene}_p3_p4_merged_by_ts_merged.csv", merged)


def _write_empty_clip(g) -> None:
    """A clip whose datasets hold zero frames (a clip shorter than one frame)."""
    import h5py

    g.create_dataset("timestamps", data=np.zeros(0, np.int64))
    g.create_dataset("rgb_images_jpeg", (0,), dtype=h5py.vlen_dtype(np.uint8))
    g.create_dataset("right_pressure", data=np.zeros((0, GRID, GRID), np.float32))
    g.create_dataset("right_hand_landmarks", data=np.zeros((0, 21, 3)))
    g.create_dataset("camera_poses", data=np.zeros((0, 4, 4)))


def left_glove_grid(right: np.ndarray, wiring: str) -> np.ndarray:
    """(T, 16, 16) right-layout readings as the left glove would store them: "identity" puts the
    layout's key r-c at cell [r, c]; "anti-transpose" puts key (15-c)-(15-r) at cell [r, c]."""
    if wiring == "identity":
        return np.ascontiguousarray(right)
    out = np.empty_like(right)
    for r in range(GRID):
        for c in range(GRID):
            out[:, r, c] = right[:, GRID - 1 - c, GRID - 1 - r]
    return out


def _write_csv(path: Path, rows: list[dict], columns: list[str] = CSV_COLUMNS, delimiter: str = ",") -> None:
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=columns, delimiter=delimiter)
        w.writeheader()
        w.writerows(rows)


def release_constraints(index: int, width: int = 640, height: int = 480) -> dict:
    """One head camera per scene file."""
    return {"camera_fovs": (SCENE_FOVS_DEG[index % len(SCENES)],)}


# ------------------------------------------------------------------------------------------------
# the dataset hope-synth writes: splits as the release states them, the videos that get estimates


def write_dataset(raw, seqs, splits, mano_dir, flags):
    """Write ``seqs`` as a dataset with the given splits, stated as the release states them; returns the
    dataset's description and the videos that get estimates."""

    info = write(raw, seqs, mano_dir=mano_dir, **flags)
    split_of = {s.sequence_id: x for s, x in zip(seqs, splits)}
    by_id = {s.sequence_id: s for s in seqs}
    lists = {s: [] for s in SPLITS}
    videos = []
    for key, clip in sorted(info["clips"].items()):
        scene, name = key.split("::")
        seq = by_id[clip["sequence_id"]]
        lists[split_of[seq.sequence_id]].append(key)
        size = tuple(flags.get("image_size") or (seq.cameras[0].width, seq.cameras[0].height))
        videos.append(Video(f"{scene}/{name}", camera_hand(seq.hand, clip["world_to_cam"], mano_dir), clip["K"], size))
    (raw / "splits.json").write_text(json.dumps(lists, indent=1))
    args = ["opentouch", raw, "STORE", "--mano-dir", mano_dir, "--layout", info["layout"], "--subdiv-mesh",
            info["subdiv_mesh"], "--split-file", raw / "splits.json"]
    notes = [f"OpenTouch pressure is relative; the synthetic glove's full scale is {FULL_SCALE_KPA:g} kPa, "
             f"so add --kpa-scale {FULL_SCALE_KPA:g} to store kPa"]
    return SynthDataset("opentouch", raw, mano_dir, {s: len(v) for s, v in lists.items()}, args, notes=notes,
                        records=info), videos


def without_estimates(ds: SynthDataset) -> None:
    ds.convert_args += ["--fit-keypoints"]
    ds.notes.append("no estimates written: the command fits MANO to the release's 21 landmarks instead")
