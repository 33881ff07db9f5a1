"""`hope-convert attach-mano`: add a reconstructor's MANO estimates to an existing store.

The estimates go to `frames.zarr/estimates/<name>/mano_{global_orient,hand_pose,betas,transl,valid}`,
frame-aligned with the store. Each track's estimates file is found under ESTIMATES by the track's
sequence and camera: `<sequence>/camera_<camera>.npz` (or `camera_<camera>/` for HaWoR), else
`<track_id>.npz`. The manifest is removed while the arrays are written and rewritten with new
checksums afterwards (hope_data.store.republish), so an interrupted attach never looks complete.
The group's attributes (`hope_estimates`) record the left MANO model the betas belong to
(`mano_left_model`, "fixed" for every reconstructor format): pose a left track's estimates with it,
not with the store's own (DexYCB's ground truth, for one, is "as-released").
"""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import typer

from hope_data.errors import HopeError

FIELDS = (("mano_global_orient", "global_orient", 3), ("mano_hand_pose", "hand_pose", 45),
          ("mano_betas", "betas", 10), ("mano_transl", "transl", 3))


def _track_file(root: Path, info, fmt: str) -> Path:
    suffix = "" if fmt == "hawor" else ".npz"
    candidates = [root / info.sequence / f"camera_{info.camera}{suffix}", root / f"{info.track_id}{suffix}"]
    for c in candidates:
        if c.exists():
            return c
    raise HopeError(f"{candidates[0]}: no estimates for track {info.track_id} (also looked for {candidates[1]})")


def attach_mano(out: str | Path, estimates: str | Path, fmt: str, name: str, *, mano_dir=None,
                overwrite: bool = False) -> dict:
    """Load every track's estimates, then write them all; returns the new manifest."""
    import re

    from hope_data.hand_estimates import LEFT_MODEL, load_estimates
    from hope_data.store import open_store, republish

    if not re.fullmatch(r"[a-z0-9_]+", name):
        raise HopeError(f"--name: {name!r} must use only a-z, 0-9 and _")
    store = open_store(out)
    if not hasattr(store, "group"):
        raise HopeError(f"{out}: attach to each part store of a multi-part dataset separately")
    if store.has_group(f"estimates/{name}") and not overwrite:
        raise HopeError(f"{out}: estimates/{name} exists; pass --overwrite to replace it")
    root = Path(estimates)
    n = store.num_frames
    arrays = {k: np.zeros((n, w), np.float32) for k, _, w in FIELDS}
    valid = np.zeros(n, bool)
    notes = []
    left_model = None  # the left MANO model of the set's betas (one per set)
    camera_K = store.read("camera_K")
    for info in store.tracks:  # everything is read before anything is written
        path = _track_file(root, info, fmt)
        est = load_estimates(path, fmt, side=info.side, num_frames=info.length, mano_dir=mano_dir)
        if left_model not in (None, est.left_model):  # today's readers all give "fixed"
            raise HopeError(f"{path}: estimates for the {est.left_model!r} left MANO model, earlier tracks' for "
                            f"{left_model!r}; attach them under two names")
        left_model = est.left_model
        if est.camera_K is not None:
            from hope_data.mano import load_mano_arrays, rest_wrist_joint

            K = camera_K[info.start]
            wrist = (rest_wrist_joint(load_mano_arrays(mano_dir, info.side, left_model=est.left_model), est.betas)
                     if mano_dir else None)
            est = est.in_camera(K, wrist)
        sl = slice(info.start, info.start + info.length)
        for key, attr, _ in FIELDS:
            arrays[key][sl] = getattr(est, attr)
        valid[sl] = est.valid
        notes.extend(est.notes)
    left_model = left_model or LEFT_MODEL  # a store without tracks: the readers' model

    def update(group, manifest):
        from zarr.codecs import BloscCodec

        parent = group.require_group("estimates")
        if name in parent:
            del parent[name]
        sub = parent.create_group(name)
        comp = BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle")
        for key, arr in {**arrays, "mano_valid": valid}.items():
            dims = ["frame"] if arr.ndim == 1 else ["frame", "param"]
            sub.create_array(key, shape=arr.shape, chunks=(min(max(n, 1), 4096), *arr.shape[1:]), dtype=arr.dtype,
                             dimension_names=dims, compressors=comp, overwrite=True)[:] = arr
        sub.attrs["hope_estimates"] = {"format": fmt, "source": str(root), "frames_valid": int(valid.sum()),
                                       "mano_left_model": left_model, "notes": notes[:200]}
        attached = dict(manifest.get("estimates", {}))
        attached[name] = {"format": fmt, "frames_valid": int(valid.sum()), "frames": n, "mano_left_model": left_model}
        return {"estimates": attached, "change": f"attach-mano {name} ({fmt})"}

    return republish(out, update)


def attach_command(
    out: Annotated[Path, typer.Argument(help="A published HOPE store (one part of a multi-part dataset at a time).")],
    estimates: Annotated[Path, typer.Option("--estimates", help="Folder of per-track estimates, looked up per track "
                                            "as <sequence>/camera_<camera>.npz, else <track id>.npz (HaWoR: the "
                                            "folder without .npz); `hope-convert info STORE --tracks` lists the ids.")],
    estimates_format: Annotated[str, typer.Option("--estimates-format", help="Which reconstructor wrote them: hawor "
                                                  "(a HaWoR video folder) | hamer | wilor (their stacked output npz) | "
                                                  "hope (the plain npz of hope_data/hand_estimates/hope_npz.py).")],
    name: Annotated[str, typer.Option("--name", help="Name under frames.zarr/estimates/ (a-z, 0-9, _); a training "
                                      "config selects it with hand_input.")],
    mano_dir: Annotated[Optional[Path], typer.Option("--mano-dir", help="MANO folder (HaWoR and re-targeted "
                                                     "translations need it; or HOPE_MANO_DIR).")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace estimates/<name>.")] = False,
) -> None:
    """Attach hand-reconstructor MANO estimates to an existing store as estimates/<name>/mano_* (frame-aligned)."""
    import os

    md = mano_dir or os.environ.get("HOPE_MANO_DIR")
    manifest = attach_mano(out, estimates, estimates_format, name, mano_dir=md, overwrite=overwrite)
    info = manifest["estimates"][name]
    typer.echo(f"{out}: estimates/{name} attached ({info['frames_valid']} of {info['frames']} frames valid)")
