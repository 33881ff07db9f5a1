"""Hand-reconstructor estimates as MANO parameters in the schema's convention.

Every importer returns an `Estimates`: one hand over one video, dense over its frames, with
axis-angle rotations, absolute (flat-hand-mean) finger pose, translation in metres in the camera
frame of the video, and a `valid` mask. Left hands are in true left-MANO convention (the mirrored
right-hand parameters HaMeR/WiLoR emit are converted by negating y and z of every axis-angle).
Their betas belong to the "fixed" left MANO model (`LEFT_MODEL`, hope_data.mano.LEFT_MODELS): HaMeR,
WiLoR and HaWoR build their left layer with the left shapedirs fix, so whatever poses these betas
(the rest wrist joint of a frame change, the vertices) loads MANO with ``left_model=est.left_model``.

Formats (`FORMATS`): `hawor` (a HaWoR video folder), `hamer` / `wilor` (the npz of stacked output
dictionaries described in `hope_data/hand_estimates/hamer.py`), `hope` (the plain npz described in
`hope_data/hand_estimates/hope_npz.py`).

The `Estimates` type and the helpers every reader shares are in `hope_data/hand_estimates/estimates.py`.
"""
from __future__ import annotations

from pathlib import Path

from hope_data.errors import HopeError
from hope_data.hand_estimates.estimates import (LEFT_MODEL, Estimates, finish, flip_to_left, require_numeric,
                                                retarget_translation)

__all__ = ["FORMATS", "LEFT_MODEL", "Estimates", "finish", "flip_to_left", "load_estimates", "require_numeric",
           "retarget_translation"]

FORMATS = ("hawor", "hamer", "wilor", "hope")


def load_estimates(path: str | Path, fmt: str, *, side: str | None = None, num_frames: int | None = None,
                   mano_dir: str | Path | None = None) -> Estimates:
    """Read one hand's estimates for one video.

    `side` picks the hand when the file holds both (HaWoR, HaMeR/WiLoR); `num_frames` is the video
    length the estimates must cover; `mano_dir` is needed by HaWoR world-space results (their
    world-to-camera change rotates about the wrist joint).
    """
    path = Path(path)
    if fmt not in FORMATS:
        raise HopeError(f"--estimates-format: expected one of {', '.join(FORMATS)}, got {fmt!r}")
    if side is not None and side not in ("right", "left"):
        raise HopeError(f"{path}: side {side!r}, expected right or left")
    if not path.exists():
        near = sorted(p.name + ("/" if p.is_dir() else "") for p in path.parent.glob("*")) if path.parent.is_dir() else []
        raise HopeError(f"{path}: estimates file not found (--estimates-format {fmt}; "
                        + (f"its folder holds {', '.join(near[:8])}{' ...' if len(near) > 8 else ''})" if near
                           else "its folder does not exist)"))
    if fmt == "hawor":
        from hope_data.hand_estimates.hawor import load_hawor

        est = load_hawor(path, side=side, num_frames=num_frames, mano_dir=mano_dir)
    elif fmt in ("hamer", "wilor"):
        from hope_data.hand_estimates.hamer import load_hamer

        est = load_hamer(path, fmt=fmt, side=side, num_frames=num_frames)
    else:
        from hope_data.hand_estimates.hope_npz import load_hope_npz

        est = load_hope_npz(path, side=side)
    return finish(est, num_frames)
