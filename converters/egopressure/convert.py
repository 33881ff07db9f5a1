"""EgoPressure: pressure baked on the MANO UV chart, sampled at each MANO vertex (kPa), eight Azure Kinect views.

Reads the Hugging Face release as laid out (formats/egopressure.md): `data/<participant>/<sequence>/`
(`annotation.parquet`, `pressure.parquet`, `cam-<c>.color.parquet`, c in d, 1..7) and
`configs/<participant>/<sequence>.json`, batch by batch with pyarrow; cameras are joined on the `frame` column
(frames start at 1; a camera's dropped frames are absent from its shard). One track per hand and camera: the
egocentric head camera (`cam-d`, posed per frame by ego_R/ego_T, metres) and the seven static ones
(`ModelViewMatrix`, millimetres). The colour JPEGs are stored as released.

MANO: `full_pose` (48 axis-angle, flat-hand, no PCA), `betas`, `transl` in the world (pad) frame, re-expressed
in each camera's frame; the released refined mesh is kept beside it (`egopressure/vertices_refined`).
Pressure: the UV map (x pressure_map_range[1] counts / 2.7125 = kPa) sampled at each vertex's UV coordinates
(`--mano-uv`: the MANO UV OBJ files), a seam vertex taking the max of its corners; the Sensel grid under each
vertex is the cross-check (`egopressure/pad_pressure_kpa`, their agreement in the manifest). Labels on
annotated frames, on palmar vertices the pad's top surface can measure (not its edge or underside); contact
where pressure > 1 kPa. Split: none published; by participant (recorded), or `--split-file`.
"""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from converters.egopressure.converter import JPEG_CHECKS, EgoPressureConverter, written_summary  # noqa: F401
from converters.options import ManoDir, Split, source_command


@source_command
def command(
    raw: Annotated[Path, typer.Argument(help="EgoPressure root (holds configs/ and data/<participant>/<sequence>/).")],
    mano_dir: ManoDir = None,
    mano_uv: Annotated[Optional[Path], typer.Option("--mano-uv", help="Folder with MANO_UV_right.obj and "
                       "MANO_UV_left.obj (the MANO website's UV files), or one .obj for both sides.",
                       show_default=False)] = None,
    split_file: Annotated[Optional[Path], typer.Option("--split-file", help="JSON {\"train\": [...], \"val\": "
                          "[...], \"test\": [...]} of participant or participant/sequence ids (default: the "
                          "recorded participant split).", show_default=False)] = None,
    cameras: Annotated[Optional[str], typer.Option("--cameras", help="Camera tokens to convert, e.g. d,1 "
                       "(default all: d,1,...,7).", show_default=False)] = None,
    jpeg_check: Annotated[str, typer.Option("--jpeg-check", help="header: JPEG markers and frame-header size "
                          "(fast); decode: also decoded at 1/8 scale.")] = "header",
    split: Split = None,
) -> EgoPressureConverter:
    """EgoPressure: UV pressure maps sampled at MANO vertices (kPa), ego and static cameras."""
    return EgoPressureConverter(raw, mano_dir, mano_uv=mano_uv, split_file=split_file, split=split, cameras=cameras,
                                jpeg_check=jpeg_check)
