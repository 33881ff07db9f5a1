"""Pictures of per-vertex labels: the hand mesh coloured by contact and pressure (palmar and
dorsal views, ground truth beside prediction), the coloured mesh projected onto frames, label
coverage per source, force over time, and a whole-track video (the frame with the translucent
mesh, the mesh coloured by its labels, the force curve with a cursor); plus
`hope-convert render STORE --track N [--video]`.

Rendering is headless: meshes go through the project's numpy z-buffer rasteriser
(hope_data.mesh_rasterizer), figures through matplotlib's Agg canvas (no display, no pyplot state).
Label pictures are drawn on the flat, zero-shape right template, where every vertex is visible
from one of the two views; vertex v is the same anatomical point on either hand side.

One job a file: `colors`, `mesh_views` (the coloured mesh in a view or over a frame), `hand_meshes` (template,
posed hands, forces), `figures`, `track_labels` (one track's labels read from a store), `video`,
`rerun_recording` and `track_pictures` (the command).
"""
from __future__ import annotations

from hope_data.pictures.colors import (CONTACT_LEGEND, CONTACT_RGB, NO_CONTACT_RGB, OUTLINE_RGB, OVERLAY_ALPHA,
                                       PRESSURE_CMAP, UNLABELLED_RGB, contact_colors, fraction_colors,
                                       pressure_colors, vertex_colors_for)
# _from_zero is private; the tests use it
from hope_data.pictures.figures import (_from_zero, coverage_figure, force_figure, image_grid_figure,  # noqa: F401
                                        label_figure)
from hope_data.pictures.hand_meshes import faces_for, force_label, frame_forces, posed_vertices, template_mesh
from hope_data.pictures.mesh_views import (View, far_side, hand_box, overlay_mesh, render_colored_mesh, resample_view,
                                           template_views)
from hope_data.pictures.rerun_recording import write_rerun
from hope_data.pictures.track_labels import TRACK_FIELDS, TrackLabels, decode_rgb, load_track, store_coverage
from hope_data.pictures.track_pictures import render_command, render_track
from hope_data.pictures.video import render_video

__all__ = [
    "CONTACT_LEGEND", "CONTACT_RGB", "NO_CONTACT_RGB", "OUTLINE_RGB", "OVERLAY_ALPHA", "PRESSURE_CMAP", "TRACK_FIELDS",
    "UNLABELLED_RGB", "TrackLabels", "View", "contact_colors", "coverage_figure", "decode_rgb", "faces_for",
    "far_side", "force_figure", "force_label", "fraction_colors", "frame_forces", "hand_box", "image_grid_figure",
    "label_figure", "load_track", "overlay_mesh", "posed_vertices", "pressure_colors", "render_colored_mesh",
    "render_command", "render_track", "render_video", "resample_view", "store_coverage", "template_mesh",
    "template_views", "vertex_colors_for", "write_rerun",
]
