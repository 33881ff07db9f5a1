"""Write synthetic pad sequences in EgoPressure's released layout (../shared/formats/egopressure.md).

`data/<participant>/<sequence>/{annotation,pressure}.parquet` and `cam-<c>.color.parquet` (c in d, 1..7), one
row per frame with an integer `frame` from 1, flat float lists, JPEG structs {bytes, path};
`configs/<participant>/<sequence>.json` (camera_calibrations "0".."7", participant). The real quirks: frames
start at 1, each static camera drops some frames (absent rows), frames without annotation have null MANO and
map fields (`has_annotation` false) while force and the ego pose are there.

The world's pad frame (origin at sensel (0, 0), x along columns, y along rows, z up, 1.25 mm pitch) is turned
into EgoPressure's (origin at the pad centre, +z down: a half turn about x); the pad map is resampled at the
centres of EgoPressure's slightly larger cells (240 x 137.5 mm over 185 x 105) and written in counts. The
per-vertex ground truth is baked into a 224 x 224 UV map on the stand-in UV chart (`write_mano_uv`: the MANO UV
OBJ format, two charts, palmar and the rest, so the boundary vertices sit on a seam), normalised by its maximum.
The released mesh is the nominal MANO mesh plus a small displacement along the vertex normals, as the real
refinement. Awkward cases are extra copies of the first sequence.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from converters.egopressure.release import CONFIG_KEY, FORCE_SHAPE, KPA_PER_COUNT, PAD_HALF_X, PAD_HALF_Y
from hope_data.synth.dataset import SPLITS, SynthDataset, Video, camera_hand, count_splits
from hope_data.synth.sequence import SynthSequence
from hope_data.synth.world import PRESS_GRASPS

PLAN = {"name": "egopressure", "kinds": ("pad",), "grasps": PRESS_GRASPS, "cameras": 8, "style": "ego+orbit",
        "left": 0.3, "left_model": "as-released"}
PARTICIPANT_OF_SPLIT = {"train": "p_001", "val": "p_007", "test": "p_005"}  # the recorded split puts them there
GESTURES = {"palm_press": ("press_palm_low_x5", "press_palm-and-fingers_high_x5", "press_flat_onebyone_low_3x"),
            "fingertip_press": ("index_press_high_x5", "press_fingers_low_5x", "index_press_push_x5")}
TOKENS = ("d", "1", "2", "3", "4", "5", "6", "7")
MAP_SIZE = 224
DISPLACEMENT_M = 0.0004  # the refinement's scale: the nominal mesh is ~1 mm off the released one in the real data
ROW_GROUP = 16
SYNTH_PITCH_M = 0.00125
# synthetic pad frame -> EgoPressure world: x' = x - 92 pitch, y' = 52 pitch - y, z' = -z (a proper rotation)
PAD_TO_EGO = np.array([[1.0, 0, 0, -92 * SYNTH_PITCH_M], [0, -1.0, 0, 52 * SYNTH_PITCH_M], [0, 0, -1.0, 0],
                       [0, 0, 0, 1.0]])


def release_constraints(index: int, width: int = 640, height: int = 480) -> dict:
    """Left hands posed with the left MANO file as released (EgoPressure's fits)."""
    return {"left_model": PLAN["left_model"]}


# -- the stand-in UV chart ------------------------------------------------------------------------------
def uv_layout(arrays) -> tuple[np.ndarray, np.ndarray]:
    """(vt (T, 2), face_vt (F, 3)): palmar faces on the left half of the chart, the others on the right, each a
    projection of the template along the palm normal, so every vertex of both kinds of face sits on a seam."""
    from hope_data.mano import palm_side

    palm = palm_side(arrays)
    faces = np.asarray(arrays.faces)
    normal = palm.normal / np.linalg.norm(palm.normal)
    a = np.cross(normal, [0.0, 0.0, 1.0] if abs(normal[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    xy = arrays.v_template @ np.stack([a, b], 1)
    xy = (xy - xy.min(0)) / np.ptp(xy, 0).max()  # (V, 2) in [0, 1]
    chart = (~palm.palmar[faces].all(1)).astype(int)  # 0 palmar, 1 the rest
    corner_vt = np.zeros(faces.shape, np.int64)
    vt = []
    for k in (0, 1):
        used = np.unique(faces[chart == k])
        index = np.full(len(xy), -1)
        index[used] = np.arange(used.size) + len(vt)
        vt += [[0.02 + 0.46 * x + 0.5 * k, 0.04 + 0.92 * y] for x, y in xy[used]]
        corner_vt[chart == k] = index[faces[chart == k]]
    return np.array(vt), corner_vt


def write_mano_uv(path: Path, arrays) -> Path:
    """A stand-in `MANO_UV_<side>.obj` (v, vt, f v/vt lines, 1-based, as the MANO website's files)."""
    vt, face_vt = uv_layout(arrays)
    lines = ["# stand-in MANO UV chart (not MANO's): palmar chart u < 0.5, the rest u > 0.5"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in arrays.v_template]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in vt]
    lines += [f"f {a + 1}/{ta + 1} {b + 1}/{tb + 1} {c + 1}/{tc + 1}"
              for (a, b, c), (ta, tb, tc) in zip(np.asarray(arrays.faces), face_vt)]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def bake_uv_map(values: np.ndarray, vt: np.ndarray, face_v: np.ndarray, face_vt: np.ndarray, size: int = MAP_SIZE):
    """(size, size) texture of per-vertex values interpolated over the UV triangles (0 where none)."""
    from hope_data import mesh_rasterizer as raster

    xy = np.stack([vt[:, 0] * (size - 1), (1 - vt[:, 1]) * (size - 1)], 1)
    corner_values = np.zeros(len(vt))
    corner_values[face_vt.ravel()] = np.asarray(values, np.float64)[face_v.ravel()]
    out = np.zeros(size * size, np.float32)
    pix, face, l1, l2 = raster.rasterize(xy, np.zeros(len(vt)), face_vt, size, size)
    out[pix] = raster.interpolate(corner_values[:, None], face_vt, face, l1, l2)[:, 0]
    return out.reshape(size, size)


# -- Parquet columns -------------------------------------------------------------------------------------
def list_column(rows: np.ndarray, present: np.ndarray | None = None, value_type=None):
    """A list<float32> column of flat rows (N, ...), null where `present` is False."""
    import pyarrow as pa

    rows = np.asarray(rows)
    n = len(rows)
    flat = rows.reshape(n, -1)
    present = np.ones(n, bool) if present is None else np.asarray(present, bool)
    size = flat.shape[1]
    offsets = np.concatenate([[0], np.cumsum(np.where(present, size, 0))]).astype(np.int32)
    values = pa.array(flat[present].reshape(-1).astype(np.float32), type=value_type or pa.float32())
    mask = pa.array(~present) if not present.all() else None
    return pa.ListArray.from_arrays(pa.array(offsets), values, mask=mask)


def write_shard(path: Path, columns: dict) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(columns), path, row_group_size=ROW_GROUP)


def image_column(jpegs: list[bytes], frames: np.ndarray, token: str):
    import pyarrow as pa

    return pa.StructArray.from_arrays([pa.array(jpegs, pa.binary()),
                                       pa.array([f"cam-{token}/{int(f):06d}.jpeg" for f in frames])], ["bytes", "path"])


# -- one sequence from explicit arrays ------------------------------------------------------------------------
def write_sequence_files(root: Path, participant: str, sequence: str, hand: dict, pressure: dict, cameras: list[dict],
                         participant_meta: dict | None = None) -> str:
    """Write one sequence. `hand`: frames (N,), annotated (N,), side, vertices (N, 778, 3), normals,
    displacement (N, 778), betas (N, 10), full_pose (N, 48), transl (N, 3), ego_w2c (N, 4, 4) (all world = pad
    frame, metres); `pressure`: force (N, 105, 185) counts, map (N, 224, 224) normalised, map_max (N,), has_map
    (N,), optional map_min (N,) (pressure_map_range[0], else 0); `cameras`: dicts token, K, size (W, H), w2c
    (static: (4, 4) metres), frames, jpegs. Returns the unit id."""
    import pyarrow as pa

    seq_dir = root / "data" / participant / sequence
    frames, ann = np.asarray(hand["frames"], np.int64), np.asarray(hand["annotated"], bool)
    n = len(frames)
    write_shard(seq_dir / "annotation.parquet", {
        "frame": pa.array(frames), "has_annotation": pa.array(ann), "hand_side": pa.array([hand["side"]] * n),
        **{k: list_column(hand[k], ann)
           for k in ("vertices", "betas", "full_pose", "transl", "normals", "displacement")},
        "joint_position": list_column(np.zeros((n, 21, 3)), ann),
        "visible_vertices": list_column(np.ones((n, 7, 778)), ann),
        "ego_R": list_column(hand["ego_w2c"][:, :3, :3]), "ego_T": list_column(hand["ego_w2c"][:, :3, 3])})
    has_map = np.asarray(pressure["has_map"], bool)
    ranges = np.stack([pressure.get("map_min", np.zeros(n)), pressure["map_max"]], 1)
    write_shard(seq_dir / "pressure.parquet", {
        "frame": pa.array(frames), "force": list_column(pressure["force"]),
        "pressure_map": list_column(pressure["map"][..., None], has_map),
        "pressure_map_range": list_column(ranges, has_map)})
    calib = {}
    for cam in cameras:
        K = np.asarray(cam["K"], np.float64)
        entry = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "ImageSizeX": cam["size"][0],
                 "ImageSizeY": cam["size"][1], "SerialNo": f"00{CONFIG_KEY[cam['token']]}9912", "DepthToColor":
                 np.eye(4).tolist(), **{k: 0.0 for k in ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")}}
        if cam["token"] != "d":
            mvm = np.asarray(cam["w2c"], np.float64).copy()
            mvm[:3, 3] *= 1000.0  # the release's ModelViewMatrix takes world points in millimetres
            entry["ModelViewMatrix"] = mvm.tolist()
        calib[CONFIG_KEY[cam["token"]]] = entry
        write_shard(seq_dir / f"cam-{cam['token']}.color.parquet",
                    {"frame": pa.array(np.asarray(cam["frames"], np.int64)),
                     "image": image_column(cam["jpegs"], cam["frames"], cam["token"])})
    config = {"camera_calibrations": calib, "participant": {"id": participant, "hand_side": hand["side"],
                                                             **(participant_meta or {})}, "sequence_name": sequence}
    path = root / "configs" / participant / f"{sequence}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(config, indent=1))
    return f"{participant}/{sequence}"


# -- a world sequence in the release's terms ----------------------------------------------------------------
def ego_force_counts(pad_kpa: np.ndarray) -> np.ndarray:
    """(F, 105, 185) kPa on the world's 1.25 mm grid -> counts at the centres of EgoPressure's cells."""
    rows, cols = FORCE_SHAPE
    x = (np.arange(cols) + 0.5) * 2 * PAD_HALF_X / cols - PAD_HALF_X
    y = (np.arange(rows) + 0.5) * 2 * PAD_HALF_Y / rows - PAD_HALF_Y
    mx, my = np.meshgrid(((x + 92 * SYNTH_PITCH_M) / SYNTH_PITCH_M).astype(np.float32),
                         ((52 * SYNTH_PITCH_M - y) / SYNTH_PITCH_M).astype(np.float32))
    return np.stack([cv2.remap(np.asarray(m, np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
                     for m in pad_kpa]) / KPA_PER_COUNT


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = verts[:, faces]
    fn = np.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0])
    out = np.zeros_like(verts)
    for k in range(3):
        np.add.at(out, (slice(None), faces[:, k]), fn)
    return out / np.maximum(np.linalg.norm(out, axis=-1, keepdims=True), 1e-12)


def world_hand(seq: SynthSequence, mano_dir, unannotated: tuple[int, ...]) -> tuple[dict, np.ndarray]:
    """The release's `hand` dict (write_sequence_files) of a world sequence, and world -> EgoPressure (4, 4)."""
    from hope_data.mano import load_mano_arrays, rest_wrist_joint, transform_mano_to_frame

    if seq.pad_to_world is None:
        raise ValueError(f"{seq.sequence_id}: not a pad sequence (EgoPressure's world is its pad)")
    h, n = seq.hand, seq.num_frames
    to_ego = PAD_TO_EGO @ np.linalg.inv(seq.pad_to_world)
    arrays = load_mano_arrays(mano_dir, h.side, PLAN["left_model"])
    betas = np.repeat(np.asarray(h.betas, np.float64)[None], n, 0)
    orient, transl = transform_mano_to_frame(h.global_orient, h.transl, to_ego[:3, :3], to_ego[:3, 3],
                                             rest_wrist_joint(arrays, betas))
    nominal = np.asarray(h.vertices, np.float64) @ to_ego[:3, :3].T + to_ego[:3, 3]
    normals = vertex_normals(nominal, np.asarray(arrays.faces))
    displacement = DISPLACEMENT_M * np.sin(np.arange(778) * 0.37)[None].repeat(n, 0)
    annotated = np.asarray(h.present, bool).copy()
    annotated[[f for f in unannotated if 0 <= f < n]] = False
    ego = seq.cameras[0].world_to_cam @ np.linalg.inv(to_ego)
    return {"frames": np.arange(1, n + 1), "annotated": annotated, "side": h.side,
            "vertices": nominal + displacement[..., None] * normals, "normals": normals, "displacement": displacement,
            "betas": betas, "full_pose": np.concatenate([orient, h.hand_pose], 1), "transl": transl,
            "ego_w2c": np.repeat(ego[None], n, 0)}, to_ego


def world_pressure(seq: SynthSequence, hand: dict, uv_tables: tuple) -> dict:
    vt, face_v, face_vt = uv_tables
    counts = np.asarray(seq.pressure_kpa, np.float64) / KPA_PER_COUNT
    maps = np.stack([bake_uv_map(c, vt, face_v, face_vt) for c in counts])
    peak = maps.reshape(len(maps), -1).max(1)
    has_map = hand["annotated"]
    return {"force": ego_force_counts(seq.pad_pressure_kpa), "map": maps / np.maximum(peak, 1e-9)[:, None, None],
            "map_max": peak, "has_map": has_map}


def _jpeg(cam, t: int) -> bytes:
    if cam.images and t < len(cam.images):
        return cam.images[t]
    img = np.full((cam.height, cam.width, 3), 90, np.uint8)
    cv2.putText(img, f"cam {cam.camera_id} t {t}", (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2)
    return cv2.imencode(".jpg", img)[1].tobytes()


def dropped(c: int, n: int) -> np.ndarray:
    """Frame indices static camera c (1..7) did not capture: a deterministic few per camera, never the ego's."""
    return np.array([f for f in range(n) if c > 0 and (f * 7 + c * 3) % 11 == 0 and f > 0], int)


def world_cameras(seq: SynthSequence, to_ego: np.ndarray) -> list[dict]:
    n = seq.num_frames
    out = []
    for c, cam in enumerate(seq.cameras[:len(TOKENS)]):
        keep = np.setdiff1d(np.arange(n), dropped(c, n))
        out.append({"token": TOKENS[c], "K": cam.K, "size": (cam.width, cam.height),
                    "w2c": np.asarray(cam.world_to_cam, np.float64) @ np.linalg.inv(to_ego),
                    "frames": keep + 1, "jpegs": [_jpeg(cam, int(t)) for t in keep]})
    return out


def sequence_name(participant: str, seq: SynthSequence, k: int) -> str:
    options = GESTURES.get(seq.grasp, ("press_palm_low_x5",))
    return f"{participant}_{options[k % len(options)]}{'' if k < len(options) else f'_{k}'}_{seq.hand.side}"


def write(out_dir, sequences: list[SynthSequence], *, mano_dir=None, participants: list[str] | None = None,
          unannotated: tuple = (0,), truncated_parquet: bool = False, null_mano_row: bool = False) -> list[dict]:
    """Write every sequence (participant `participants[i]`, default p_001) and the stand-in UV files under
    `out_dir/mano_uv/`; awkward cases are extra copies of the first sequence: `truncated_parquet` (its
    annotation.parquet cut in half), `null_mano_row` (full_pose null on an annotated frame). Returns one record per
    sequence folder: unit, index into `sequences`, case ("" for a clean one)."""
    from hope_data.mano import load_mano_arrays
    from hope_data.synth.world import standin_dir

    mano_dir = Path(mano_dir) if mano_dir is not None else standin_dir()
    root = Path(out_dir)
    uv = {}
    for side in ("right", "left"):
        arrays = load_mano_arrays(mano_dir, side, PLAN["left_model"])
        write_mano_uv(root / "mano_uv" / f"MANO_UV_{side}.obj", arrays)
        vt, face_vt = uv_layout(arrays)
        uv[side] = (vt, np.asarray(arrays.faces), face_vt)
    cases = [("", i) for i in range(len(sequences))]
    cases += [(case, 0) for flag, case in ((truncated_parquet, "truncated_parquet"), (null_mano_row, "null_mano_row"))
              if flag]
    records, count = [], {}
    for case, i in cases:
        seq = sequences[i]
        participant = (participants or ["p_001"] * len(sequences))[i]
        k = count[participant] = count.get(participant, -1) + 1
        hand, to_ego = world_hand(seq, mano_dir, unannotated)
        pressure = world_pressure(seq, hand, uv[seq.hand.side])
        if case == "null_mano_row":
            hand["full_pose"] = hand["full_pose"].copy()
            hand["full_pose"][np.flatnonzero(hand["annotated"])[0]] = np.nan
        unit = write_sequence_files(root, participant, sequence_name(participant, seq, k), hand, pressure,
                                    world_cameras(seq, to_ego))
        if case == "null_mano_row":  # rewrite the row as a null list (NaN above marks which row)
            _null_pose_row(root / "data" / unit / "annotation.parquet")
        if case == "truncated_parquet":
            path = root / "data" / unit / "annotation.parquet"
            path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
        records.append({"unit": unit, "index": i, "case": case, "sequence_id": seq.sequence_id})
    return records


def _null_pose_row(path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    rows = table.column("full_pose").to_pylist()
    rows = [None if r is not None and any(np.isnan(r)) else r for r in rows]
    column = pa.array(rows, pa.list_(pa.float32()))
    table = table.set_column(table.schema.get_field_index("full_pose"), "full_pose", column)
    pq.write_table(table, path, row_group_size=ROW_GROUP)


# ------------------------------------------------------------------------------------------------
# the dataset hope-synth writes: the participant split the converter records, the videos that get estimates


def write_dataset(raw, seqs, splits, mano_dir, flags):
    """Write ``seqs`` with each sequence's participant chosen so that the recorded split gives ``splits``."""
    raw = Path(raw)
    participants = [PARTICIPANT_OF_SPLIT[s] for s in splits]
    records = write(raw, seqs, mano_dir=mano_dir, participants=participants, **flags)
    videos = []
    for r in records:
        if r["case"]:
            continue
        seq = seqs[r["index"]]
        _, to_ego = world_hand(seq, mano_dir, ())
        for c, cam in enumerate(seq.cameras[:len(TOKENS)]):
            videos.append(Video(f"{r['unit']}/cam-{TOKENS[c]}",
                                camera_hand(seq.hand, cam.world_to_cam, mano_dir, PLAN["left_model"]),
                                np.asarray(cam.K, np.float64), (cam.width, cam.height)))
    got = [s for s in splits if s in SPLITS]
    return SynthDataset("egopressure", raw, mano_dir, count_splits(got),
                        ["egopressure", raw, "STORE", "--mano-dir", mano_dir, "--mano-uv", raw / "mano_uv"],
                        records=records), videos
