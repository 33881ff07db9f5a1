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

`write_dataset` is what `hope-synth` and the demo (`hope_apps.demo`) both call.
"""
from __future__ import annotations

from pathlib import Path

from converters.registry import NAMES
from converters.registry import source as registered
from hope_data.errors import HopeError
from hope_data.synth import estimates_writer as est
from hope_data.synth import world
from hope_data.synth.dataset import SPLITS, SynthDataset, plan_splits

__all__ = ["SPLITS", "SynthDataset", "plan_splits", "write_dataset", "make_sequences", "release_constraints"]


def release_constraints(source: str, index: int, width: int = 640, height: int = 480) -> dict:
    """make_sequence options for a source's sequence ``index`` that keep what its release holds fixed
    (its synth module's release_constraints)."""
    return registered(source).synth.release_constraints(index, width, height)


def make_sequences(source: str, n: int, frames: int, seed: int, mano_dir=None, **kwargs) -> list:
    """``n`` sequences suited to ``source`` (its synth module's PLAN and release constraints), deterministic
    for the seed; the options as hope_data.synth.world.make_sequences takes them."""
    synth = registered(source).synth
    return world.make_sequences(synth.PLAN, n, frames, seed, mano_dir, constraints=synth.release_constraints, **kwargs)


def check_choices(source: str, estimates: str | None, noise) -> est.EstimateNoise:
    """Refuse an unknown source, estimates format or noise level before anything is written."""
    if source not in NAMES:
        raise HopeError(f"hope-synth: field 'SOURCE' is {source!r}, expected one of {', '.join(NAMES)}")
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
    entry = registered(source)
    flags = {**getattr(entry.synth, "CLEAN_FLAGS", {}), **(flags or {})}
    ds, videos = entry.synth.write_dataset(raw, list(sequences), splits, mano_dir, flags)
    if estimates is not None:
        root = raw / "estimates"
        written = [est.write_video(root / v.base, estimates, v.hand, v.K, v.image_size, mano_dir, noise=noise,
                                   seed=seed * 100_003 + k) for k, v in enumerate(videos)]
        if ds.example is not None:
            write_example(raw / EXAMPLE, ds.example, written[ds.example[1]])
        ds.estimates, ds.estimates_format = root, estimates
        if entry.reads_estimates:  # the converter reads them as its MANO input
            ds.convert_args += ["--estimates", str(root), "--estimates-format", estimates]
        else:
            ds.estimates_name = estimates if noise.is_zero else f"{estimates}_noisy"
        if not noise.is_zero:
            ds.notes.append(f"estimates carry tracker noise: RMS {noise.translation_mm:g} mm translation, "
                            f"{noise.orientation_deg:g} deg orientation, {noise.joint_pose_deg:g} deg per joint, "
                            f"shape std {noise.shape_std:g} per beta")
    elif hasattr(entry.synth, "without_estimates"):
        entry.synth.without_estimates(ds)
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


