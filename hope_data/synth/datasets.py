"""A synthetic dataset per source, ready for its real converter: the raw layout (the source's fixture
writer), train/val/test splits stated the way the real dataset states them, a hand reconstructor's
estimates for every video, and the `hope-convert` commands that convert it.

Splits: PVDB by fold folder (`data/train_fold_1`, `val_fold_5`, `test`, each with a participant of
that fold); OpenTouch by a split file (`splits.json`, passed with `--split-file`); DexYCB by its s0
rule on the sequence's position in the subject folder (one subject, so train and test: s0 holds
out every fifth sequence, and only subjects 01-02 give val); ARCTIC by
`splits_json/protocol_p1.json` / `p2.json`; MOW by `splits/mow_test.npy` (an evaluation set).

Estimates go to `RAW/estimates/`, one file (HaWoR: folder) per video, where the reader looks:
PVDB `<participant>/<sequence>/camera_<c>`, OpenTouch `<scene>/<clip>`, DexYCB
`<subject>/<sequence>/camera_<serial>`, ARCTIC `<subject>/<sequence>/<view>/<side>` (the track id;
a hand the world does not have is never detected), MOW `<image id>`. Sources with ground-truth
MANO (DexYCB, ARCTIC, MOW) take them with `hope-convert attach-mano`. Each video's intrinsics are
read back from what the writer wrote, so that a HaMeR/WiLoR/HaWoR translation re-expressed for the
stored camera lands on the ground truth.

`write_dataset` is what `hope-synth` and the demo (`hope_model.demo`) both call.
"""
from __future__ import annotations

import json
import shlex
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from hope_data.errors import HopeError
from hope_data.synth.writers import estimates as est

SPLITS = ("train", "val", "test")
PVDB_FOLDS = {"train": "train_fold_1", "val": "val_fold_5", "test": "test"}
DEXYCB_SUBJECT = 2  # 20200820-subject-03: s0 puts every fifth sequence in test
# The newcomer's dataset is clean; the writers' awkward cases stay available as flags (--nan-landmark-frames ...).
CLEAN_FLAGS = {
    "opentouch": dict(nan_landmark_frames=False, stale_landmark_frames=False, mismatched_lengths=False, dead_taxels=0,
                      low_rest_taxel=False, unlabelled_clip=False, timestamp_join_row=False),
}
OPENTOUCH_FULL_SCALE_KPA = 30.0  # the synthetic glove's p_max_kpa: --kpa-scale 30 turns its relative pressure into kPa


@dataclass
class Video:
    """One video's estimates: where they go (under RAW/estimates, without suffix) and what they show."""

    base: str
    hand: est.CameraHand
    K: np.ndarray
    image_size: tuple[int, int]


@dataclass
class SynthDataset:
    source: str
    raw: Path
    mano_dir: Path
    splits: dict[str, int]  # sequences per split
    convert_args: list[str]  # hope-convert arguments; "STORE" stands for the output store
    estimates: Path | None = None
    estimates_format: str | None = None
    estimates_name: str | None = None  # attach-mano --name, for sources with ground-truth MANO
    notes: list[str] = field(default_factory=list)
    records: object = None  # what the source's writer returned
    example: tuple[Path, int, float] | None = None  # (frames folder, index into the videos, fps): hope-predict's try-out

    def commands(self, store) -> list[list[str]]:
        """hope-convert argument lists, in order: the conversion, then attach-mano when needed."""
        out = [[str(store) if a == "STORE" else str(a) for a in self.convert_args]]
        if self.estimates_name:
            out.append(["attach-mano", str(store), "--estimates", str(self.estimates), "--estimates-format",
                        str(self.estimates_format), "--name", self.estimates_name, "--mano-dir", str(self.mano_dir)])
        return out

    def shell_lines(self, store) -> list[str]:
        return [" ".join(shlex.quote(a) for a in ["hope-convert", *argv]) for argv in self.commands(store)]


def plan_splits(n: int) -> list[str]:
    """Split of each of n sequences: about 70/10/20, each split non-empty once n allows (n >= 3)."""
    n_test = max(1, round(0.2 * n)) if n >= 2 else 0
    n_val = max(1, round(0.1 * n)) if n >= 3 else 0
    return ["train"] * (n - n_val - n_test) + ["val"] * n_val + ["test"] * n_test


def _count(splits) -> dict[str, int]:
    return {s: int(sum(x == s for x in splits)) for s in SPLITS}


def check_choices(source: str, estimates: str | None, noise) -> est.EstimateNoise:
    """Refuse an unknown source, estimates format or noise level before anything is written."""
    if source not in WRITERS:
        raise HopeError(f"hope-synth: field 'SOURCE' is {source!r}, expected one of {', '.join(WRITERS)}")
    if estimates is not None and estimates not in est.FORMATS:
        raise HopeError(f"--estimates: expected one of {', '.join(est.FORMATS)} or none, got {estimates!r}")
    return est.noise_level(noise)


def write_dataset(source: str, raw, sequences: list, mano_dir, *, estimates: str | None = "hope",
                  noise="none", seed: int = 0, splits: list[str] | None = None, flags: dict | None = None) -> SynthDataset:
    """Write ``sequences`` as a ``source`` dataset under ``raw`` with splits and estimates (``estimates=None``: none).

    ``splits`` gives each sequence's split (default ``plan_splits``); DexYCB places the sequences so
    that its s0 rule gives those splits where it can. ``flags`` go to the source's writer.
    """
    noise = check_choices(source, estimates, noise)
    raw, mano_dir = Path(raw), Path(mano_dir)
    splits = list(splits) if splits is not None else plan_splits(len(sequences))
    if len(splits) != len(sequences) or not set(splits) <= set(SPLITS):
        raise HopeError(f"splits: expected one of {', '.join(SPLITS)} per sequence, got {splits}")
    flags = {**CLEAN_FLAGS.get(source, {}), **(flags or {})}
    ds, videos = WRITERS[source](raw, list(sequences), splits, mano_dir, flags)
    if estimates is not None:
        root = raw / "estimates"
        written = [est.write_video(root / v.base, estimates, v.hand, v.K, v.image_size, mano_dir, noise=noise,
                                   seed=seed * 100_003 + k) for k, v in enumerate(videos)]
        if ds.example is not None:
            write_example(raw / EXAMPLE, ds.example, written[ds.example[1]])
        ds.estimates, ds.estimates_format = root, estimates
        if source in ("pvdb", "opentouch"):  # the converter reads them as its MANO input
            ds.convert_args += ["--estimates", str(root), "--estimates-format", estimates]
        else:
            ds.estimates_name = estimates if noise.is_zero else f"{estimates}_noisy"
        if not noise.is_zero:
            ds.notes.append(f"estimates carry tracker noise: RMS {noise.translation_mm:g} mm translation, "
                            f"{noise.orientation_deg:g} deg orientation, {noise.joint_pose_deg:g} deg per joint, "
                            f"shape std {noise.shape_std:g} per beta")
    elif source == "pvdb":
        ds.notes.append("no estimates written: the PVDB converter needs --estimates (PVDB ships no hand pose)")
    elif source == "opentouch":
        ds.convert_args += ["--fit-keypoints"]
        ds.notes.append("no estimates written: the command fits MANO to the release's 21 landmarks instead")
    return ds


EXAMPLE = "example"  # RAW/example/: one video and its estimates, to try hope-predict on


def write_example(folder: Path, example: tuple[Path, int, float], estimates_path: Path) -> None:
    """folder/video.mp4 from one camera's frames, and a copy of that video's estimates (estimates.npz, or the
    estimates/ folder for HaWoR): hope-predict's input as a user has it, a video file and its estimates."""
    import shutil

    import cv2

    frames, _, fps = example
    folder.mkdir(parents=True, exist_ok=True)
    paths = sorted(frames.glob("*.jpg"))
    first = cv2.imread(str(paths[0]))
    video = cv2.VideoWriter(str(folder / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), float(fps),
                            (first.shape[1], first.shape[0]))
    if not video.isOpened():
        raise HopeError(f"{folder / 'video.mp4'}: OpenCV cannot write an mp4 here (no mp4v encoder)")
    try:
        for p in paths:
            video.write(cv2.imread(str(p)))
    finally:
        video.release()
    target = folder / ("estimates" if estimates_path.is_dir() else f"estimates{estimates_path.suffix}")
    shutil.rmtree(target, ignore_errors=True) if target.is_dir() else None
    (shutil.copytree if estimates_path.is_dir() else shutil.copyfile)(estimates_path, target)


# ------------------------------------------------------------------------------------------------
# per source: write the raw layout and its splits; list the videos that get estimates


def _left_model(source: str) -> str:
    from hope_data.synth.world import SOURCE_PLANS

    return SOURCE_PLANS[source].get("left_model", "fixed")


def _camera_hand(hand, world_to_cam, mano_dir, left_model: str = "fixed") -> est.CameraHand:
    """A reconstructor's view of a world hand: its parameters in the camera frame, for the "fixed" left
    model that HaMeR, WiLoR and HaWoR fit. A left hand the source posed with the file as released is
    re-expressed with the root joint where it is (the shapes of the two left models differ; no betas
    give one the other's mesh): transl + J0(as released) - J0(fixed)."""
    if hand.side == "left" and left_model == "as-released":
        from dataclasses import replace

        from hope_data.mano import get_layer, rest_wrist_joint

        betas = np.asarray(hand.betas, np.float64)  # the layers are cached: no MANO file read per video
        shift = (rest_wrist_joint(get_layer(mano_dir, "left", left_model="as-released"), betas)
                 - rest_wrist_joint(get_layer(mano_dir, "left", left_model="fixed"), betas))
        hand = replace(hand, transl=np.asarray(hand.transl, np.float64) + shift)
    return est.hand_in_camera(hand, np.asarray(world_to_cam, np.float64), mano_dir)


def _pvdb(raw, seqs, splits, mano_dir, flags):
    from converters.pvdb import FOLD_PARTICIPANTS, SPLIT_OF_FOLDER
    from hope_data.synth.writers import pvdb as writer

    if "split" in flags or "participant" in flags:  # one fold folder of the user's choosing
        groups = [(flags.get("split", "test"), flags.get("participant", "9099_test_person"), list(range(len(seqs))))]
        flags = {k: v for k, v in flags.items() if k not in ("split", "participant")}
    else:
        groups = [(PVDB_FOLDS[s], FOLD_PARTICIPANTS[PVDB_FOLDS[s]].split()[0], [i for i, x in enumerate(splits) if x == s])
                  for s in SPLITS]
    videos, records, counts = [], [], {s: 0 for s in SPLITS}
    example, example_split = None, None
    for fold, participant, idx in groups:
        if not idx:
            continue
        recs = writer.write(raw, [seqs[i] for i in idx], split=fold, participant=participant, **flags)
        flags = {}  # awkward copies once, of the first sequence written
        split = SPLIT_OF_FOLDER.get(fold, fold)
        counts[split] = counts.get(split, 0) + len(idx)
        for r in recs:
            seq = seqs[idx[r["index"]]]
            if example is None or (split == "test" and example_split != "test"):  # a held-out video if there is one
                example, example_split = (raw / "data" / r["unit"] / "camera_0", len(videos), float(seq.fps)), split
            for c, cam in enumerate(seq.cameras):
                videos.append(Video(f"{participant}/{r['name']}/camera_{c}", _camera_hand(seq.hand, cam.world_to_cam, mano_dir),
                                    writer.camera_intrinsics_out(cam), writer.IMAGE_SIZE))
        records += recs
    args = ["pvdb", raw, "STORE", "--mano-dir", mano_dir]
    # the converter cannot read the rate from the files (their timesteps have no unit): it is told
    rates = sorted({float(s.fps) for s in seqs})
    if len(rates) != 1:
        raise HopeError(f"{raw}: PVDB's converter takes one frame rate (--fps); the sequences have {rates}")
    args += ["--fps", f"{rates[0]:g}"]
    return SynthDataset("pvdb", raw, mano_dir, counts, args, records=records, example=example), videos


def _opentouch(raw, seqs, splits, mano_dir, flags):
    from hope_data.synth.writers import opentouch as writer

    info = writer.write(raw, seqs, mano_dir=mano_dir, **flags)
    split_of = {s.sequence_id: x for s, x in zip(seqs, splits)}
    by_id = {s.sequence_id: s for s in seqs}
    lists = {s: [] for s in SPLITS}
    videos = []
    for key, clip in sorted(info["clips"].items()):
        scene, name = key.split("::")
        seq = by_id[clip["sequence_id"]]
        lists[split_of[seq.sequence_id]].append(key)
        size = tuple(flags.get("image_size") or (seq.cameras[0].width, seq.cameras[0].height))
        videos.append(Video(f"{scene}/{name}", _camera_hand(seq.hand, clip["world_to_cam"], mano_dir), clip["K"], size))
    (raw / "splits.json").write_text(json.dumps(lists, indent=1))
    args = ["opentouch", raw, "STORE", "--mano-dir", mano_dir, "--layout", info["layout"], "--subdiv-mesh",
            info["subdiv_mesh"], "--split-file", raw / "splits.json"]
    notes = [f"OpenTouch pressure is relative; the synthetic glove's full scale is {OPENTOUCH_FULL_SCALE_KPA:g} kPa, "
             f"so add --kpa-scale {OPENTOUCH_FULL_SCALE_KPA:g} to store kPa"]
    return SynthDataset("opentouch", raw, mano_dir, {s: len(v) for s, v in lists.items()}, args, notes=notes,
                        records=info), videos


def _dexycb(raw, seqs, splits, mano_dir, flags):
    import yaml

    from converters.dexycb import dexycb_split
    from hope_data.synth.writers import dexycb as writer

    subject = flags.pop("subject", DEXYCB_SUBJECT)
    # position i of the subject folder has split s0(i); a sequence goes to a slot of its planned split where one is left
    pools = {s: [q for q, x in zip(seqs, splits) if x == s] for s in SPLITS}
    order, got = [], []
    for i in range(len(seqs)):
        want = dexycb_split("s0", subject, 0, i)
        pool = pools[want] if pools[want] else next(p for p in (pools["train"], pools["test"], pools["val"]) if p)
        order.append(pool.pop(0))
        got.append(want)
    records = writer.write(raw, order, mano_dir=mano_dir, subject=subject, **flags)
    videos = []
    for r in records:
        seq = order[r["index"]]
        for c, cam in enumerate(seq.cameras):
            serial = writer.SERIALS[c]
            intr = yaml.safe_load((raw / "calibration" / "intrinsics" / f"{serial}_640x480.yml").read_text())["color"]
            K = np.array([[intr["fx"], 0, intr["ppx"]], [0, intr["fy"], intr["ppy"]], [0, 0, 1.0]])
            videos.append(Video(f"{r['unit']}/camera_{serial}", _camera_hand(seq.hand, cam.world_to_cam, mano_dir, _left_model("dexycb")), K,
                                (writer.WIDTH, writer.HEIGHT)))
    notes = []
    if list(got) != list(splits):
        notes.append("DexYCB's s0 rule decides the splits from each sequence's position (every fifth is test; "
                     "val only for subjects 01-02): pass --sequences 5 or more for a test split")
    return SynthDataset("dexycb", raw, mano_dir, _count(got), ["dexycb", raw, "STORE", "--mano-dir", mano_dir,
                                                                "--setup", "s0"], notes=notes, records=records), videos


def _arctic(raw, seqs, splits, mano_dir, flags):
    from hope_data.synth.writers import arctic as writer

    records = writer.write(raw, seqs, mano_dir=mano_dir, **flags)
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
                    ch = _camera_hand(seq.hand, w2c, mano_dir, _left_model("arctic"))
                    ch = replace(ch, side=side, present=np.zeros_like(ch.present), vertices=None)
                else:
                    ch = _camera_hand(h, w2c, mano_dir, _left_model("arctic"))
                videos.append(Video(f"{r['unit']}/{view}/{side}", ch, np.asarray(K, np.float64), (cam.width, cam.height)))
    return SynthDataset("arctic", raw, mano_dir, {s: len(v) for s, v in lists.items()},
                        ["arctic", raw, "STORE", "--mano-dir", mano_dir], records=records), videos


def _mow(raw, seqs, splits, mano_dir, flags):
    from converters.mow import mow_intrinsics
    from hope_data.synth.writers import mow as writer

    records = writer.write(raw, seqs, mano_dir=mano_dir, **flags)
    args = ["mow", raw, "STORE", "--mano-dir", mano_dir]
    if flags.get("split_file", True):  # HACO's split file, listing every entry (MOW is an evaluation set)
        np.save(raw / "splits" / "mow_test.npy", np.array([r["image_id"] for r in records], dtype=str))
        args += ["--split-file", raw / "splits" / "mow_test.npy"]
    videos = []
    for r in records:
        seq = seqs[r["index"]]
        cam = seq.cameras[0]
        # the store holds the zero-shape hand of the first frame in the camera (MOW has no shape)
        first = replace(seq.hand, betas=np.zeros(10), global_orient=seq.hand.global_orient[:1],
                        hand_pose=seq.hand.hand_pose[:1], transl=seq.hand.transl[:1], vertices=None,
                        present=np.ones(1, bool))
        videos.append(Video(r["image_id"], _camera_hand(first, cam.world_to_cam, mano_dir),
                            mow_intrinsics(cam.height, cam.width).astype(np.float64), (cam.width, cam.height)))
    n = len(records)
    return SynthDataset("mow", raw, mano_dir, {"train": 0, "val": 0, "test": n}, args,
                        notes=["MOW is an evaluation set: every image is in the test split"], records=records), videos


WRITERS = {"pvdb": _pvdb, "opentouch": _opentouch, "dexycb": _dexycb, "arctic": _arctic, "mow": _mow}
