"""A track as a Rerun recording (`rerun FILE.rrd`), through the optional rerun-sdk."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hope_data.errors import HopeError
from hope_data.pictures.colors import vertex_colors_for
from hope_data.pictures.hand_meshes import template_mesh
from hope_data.pictures.track_labels import TrackLabels, _curve, _times, decode_rgb


def _rerun():
    try:
        import rerun
    except ImportError:
        raise HopeError("--rerun needs the optional Rerun SDK: pip install 'hope-toolkit[viewer]' "
                        "(or pip install rerun-sdk)") from None
    return rerun


def write_rerun(track: TrackLabels, path, mano_dir) -> Path:
    """The track as a Rerun recording (`rerun FILE.rrd` opens it; the viewer LeRobot uses): on the
    `frame` and `time` timelines, the stored frames in a pinhole camera, the labelled posed mesh in
    that camera's frame (so the viewer also projects it onto the image), the flat template hand
    coloured by the same labels, and the force (or contact) curve. Needs the optional rerun-sdk."""
    rr = _rerun()
    t = track
    fr, n = t.frames, t.info.length
    verts_t, faces_t, _ = template_mesh(mano_dir)
    values, ylabel, _ = _curve(t)
    times = _times(t)
    path = Path(path)
    rec = rr.RecordingStream("hope_toolkit", recording_id=f"{t.source}-track{t.index}")
    rec.save(path)
    rec.log("scene", rr.ViewCoordinates.RDF, static=True)  # the camera frame: x right, y down, z forward
    rec.log("curve", rr.SeriesLines(names=[ylabel]), static=True)
    size = None
    for i in range(n):
        rec.set_time("frame", sequence=i)
        rec.set_time("time", duration=float(times[i]))
        frame = {k: fr[k][i] for k in ("contact", "contact_valid", "pressure", "pressure_valid")}
        rgb = np.round(vertex_colors_for(frame, t.unit, t.vmax) * 255).astype(np.uint8)
        if fr["images"] and fr["images"][i]:
            if size is None:
                h, w = decode_rgb(fr["images"][i], f"{t.store.path} track {t.index} frame {i}").shape[:2]
                size = [w, h]
            rec.log("scene/camera/image", rr.EncodedImage(contents=fr["images"][i], media_type="image/jpeg"))
        K = np.asarray(fr["camera_K"][i], np.float64)
        if size is not None and np.any(K):
            rec.log("scene/camera", rr.Pinhole(image_from_camera=K, resolution=size))
        if t.posed is not None and fr["mano_valid"][i]:
            rec.log("scene/hand", rr.Mesh3D(vertex_positions=t.posed[i], triangle_indices=t.faces, vertex_colors=rgb))
        else:
            rec.log("scene/hand", rr.Clear(recursive=False))
        rec.log("template/hand", rr.Mesh3D(vertex_positions=verts_t, triangle_indices=faces_t, vertex_colors=rgb))
        if np.isfinite(values[i]):
            rec.log("curve", rr.Scalars(float(values[i])))
    rec.flush()
    rec.disconnect()
    return path
