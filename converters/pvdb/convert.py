"""PressureVisionDB: Sensel pad pressure lifted onto MANO vertices posed from a hand reconstructor.

Reads `data/<split>/<participant>/<sequence>/` (metadata.json, camera_<c>/<t:05d>.jpg,
force/<t:05d>.pkl) and one estimates file per camera video, laid out as
`ESTIMATES/<participant>/<sequence>/camera_<c>.npz` (hope, hamer, wilor) or
`ESTIMATES/<participant>/<sequence>/camera_<c>/` (a HaWoR video folder). One track per
(sequence, camera). The hand is the side the sequence folder's name gives, else the side its path
gives (`sequence_side`, PV's rule); left hands are posed with the estimates' left MANO model
(`LEFT_MODEL`, "fixed").

Views (`--views`): `fused` (default, the paper's multi-view refinement) moves every camera's
estimate of a frame into the pad's world frame with the calibrated extrinsics and fuses them
(`fuse_views`: medoid mesh, outlier views rejected, rotations and shape averaged); the pad map is
lifted once onto the fused hand and every camera's track gets the same labels and the fused hand
expressed in its own camera frame. `per-camera` lifts each camera from its own estimate.

Lifting (`--lift`): `sample` (default) gives each palmar vertex over the pad the bilinear kPa
sample at its orthogonal foot on the pad (PV's image-space route, exact for points on the plane);
`fit` gives the per-vertex kPa whose splat onto the pad (`pad_splat_weights`, the kernel hope-eval
projects predictions with) reproduces the measured map best in least squares. Contact is
pressure > 1 kPa.

Beside the labels the store keeps, per frame, the measured pad map (`pad/pressure_kpa`, kPa as PV
converts it, not clipped: what hope-eval scores against), the cameras' disagreement before fusion
(`fusion/disagreement_mm`) and the number of views in the frame's hand (`fusion/views`); the
manifest's `pvdb` entry summarises fusion and the pad round-trip ceiling (the score a perfect
vertex predictor gets against the measured maps through these hands).

This module is the command; the folder holds the rest, one job a file: `release` (what the release states:
folds, participants, the count conversion, bounds), `reading` (metadata.json, force pickles, JPEGs),
`estimates` (the per-camera hands, posed), `fusion` (the views fused), `pad_lift` (the map lifted onto a
hand), `tracks` (one camera's track), `extras` (the per-frame arrays and the manifest's summary) and
`converter` (PVDBConverter).
"""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from converters.options import ManoDir, Split, source_command
# the converter and the names this module has always offered (tests, benchmarks)
from converters.pvdb.converter import PVDBConverter
from converters.pvdb.extras import DISAGREEMENT_ARRAY, EXTRA_ARRAYS, VIEWS_ARRAY, pvdb_summary  # noqa: F401
from converters.pvdb.fusion import DEFAULT_OUTLIER_MM, FusedHand, TrackHand, fuse_views  # noqa: F401
from converters.pvdb.pad_lift import (fit_from_weights, lift_pressure, lift_sample, pad_maps_padded,  # noqa: F401
                                      sample_bilinear)
from converters.pvdb.reading import camera_from_calibration, jpeg_problem, read_force, read_metadata  # noqa: F401
from converters.pvdb.release import (CONTACT_KPA, FOLD_PARTICIPANTS, IMAGE_SIZE, KPA_TO_COUNTS,  # noqa: F401
                                     LEFT_MODEL, SPLIT_OF_FOLDER, counts_to_kpa, sequence_side)


def convert(converter: PVDBConverter, out: str | Path, **kwargs):
    """`run_conversion` (kept for its callers: the measured pad maps and fusion arrays, once written by a
    finishing step here, are now per-frame arrays the store writer writes with every track)."""
    from converters.conversion import run_conversion

    return run_conversion(converter, out, **kwargs)


@source_command
def command(
    raw: Annotated[Path, typer.Argument(help="PVDB root (holding data/<split>/<participant>/<sequence>/).")],
    estimates: Annotated[Path, typer.Option("--estimates", help="Folder of per-camera estimates: "
                                            "<participant>/<sequence>/camera_<c>.npz, or camera_<c>/ for HaWoR.")],
    estimates_format: Annotated[str, typer.Option("--estimates-format", help="hawor | hamer | wilor | hope")] = "hope",
    mano_dir: ManoDir = None,
    views: Annotated[str, typer.Option("--views", help="fused: the cameras' estimates of a frame fused in the pad's "
                                       "world frame and labelled once (the paper's); per-camera: each camera "
                                       "lifted from its own estimate.")] = "fused",
    fusion_outlier_mm: Annotated[float, typer.Option("--fusion-outlier-mm", help="A view farther than this (mean "
                                                     "per-vertex distance) from the medoid view is left out.")]
    = DEFAULT_OUTLIER_MM,
    lift: Annotated[str, typer.Option("--lift", help="sample: bilinear kPa at each palmar vertex's foot on the pad; "
                                      "fit: least-squares vertex kPa whose splat reproduces the measured map.")]
    = "sample",
    max_height_mm: Annotated[Optional[float], typer.Option("--max-height-mm", help="Label only palmar vertices "
                                                           "at most this high above the pad.")] = None,
    fps: Annotated[float, typer.Option("--fps", help="Frame rate for timestamps (15 full, 3 small release).")] = 15.0,
    jpeg_check: Annotated[str, typer.Option("--jpeg-check", help="decode: every JPEG decoded at 1/8 scale (a frame "
                                            "that fails is masked); header: markers only (faster).")] = "decode",
    split: Split = None,
) -> PVDBConverter:
    """PressureVisionDB: planar pad pressure lifted onto MANO vertices posed from hand estimates."""
    return PVDBConverter(raw, estimates=estimates, estimates_format=estimates_format, mano_dir=mano_dir,
                         max_height_mm=max_height_mm, fps=fps, split=split, views=views,
                         fusion_outlier_mm=fusion_outlier_mm, lift=lift, jpeg_check=jpeg_check)


