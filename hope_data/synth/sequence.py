"""The synthetic world's one in-memory sequence, before any source's raw layout is written.

Everything is in metres and in a single world frame; writers convert to each source's units and
conventions. Ground-truth labels here are what a converter must recover from the raw files.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class SynthCamera:
    """A pinhole camera. ``world_to_cam`` maps world points (metres) into the camera frame."""

    camera_id: str
    K: np.ndarray  # (3, 3) float64
    world_to_cam: np.ndarray  # (4, 4) float64
    width: int
    height: int
    images: list[bytes] = field(default_factory=list)  # one JPEG per frame


@dataclass
class SynthPart:
    """One rigid object part: a mesh in its own frame and its pose per frame."""

    name: str  # "body", "top", "bottom", ...
    vertices: np.ndarray  # (Vo, 3) metres, part frame
    faces: np.ndarray  # (Fo, 3) int64
    part_to_world: np.ndarray  # (F, 4, 4)


@dataclass
class SynthHand:
    side: str  # "right" | "left"
    betas: np.ndarray  # (10,)
    global_orient: np.ndarray  # (F, 3) axis-angle, world frame
    hand_pose: np.ndarray  # (F, 45) absolute axis-angle, flat-hand-mean convention
    transl: np.ndarray  # (F, 3) metres, world frame
    vertices: np.ndarray  # (F, 778, 3) world frame
    joints: np.ndarray  # (F, 21, 3) world frame, OpenPose order
    present: np.ndarray  # (F,) bool: hand visible/annotated in this frame
    # This hand's own labels (set for every hand; for SynthSequence.hand they equal the sequence's).
    contact: np.ndarray | None = None  # (F, 778) bool
    pressure_kpa: np.ndarray | None = None  # (F, 778) float32
    distance_m: np.ndarray | None = None  # (F, 778) float32


@dataclass
class SynthSequence:
    sequence_id: str
    kind: str  # "box" | "sphere" | "cylinder" | "articulated_box" | "pad"
    grasp: str  # "fingertip_press" | "pinch" | "wrap" | "palm_press"
    fps: float
    hand: SynthHand
    parts: list[SynthPart]  # the object (one part, or "top"/"bottom" for the articulated box); the pad
    cameras: list[SynthCamera]
    # Ground truth on the 778 vertices, per frame.
    contact: np.ndarray  # (F, 778) bool: distance < contact threshold
    pressure_kpa: np.ndarray  # (F, 778) float32, zero where contact is False
    distance_m: np.ndarray  # (F, 778) float32 unsigned distance to the nearest object surface
    articulation: np.ndarray | None = None  # (F,) radians, articulated box only
    pad_pressure_kpa: np.ndarray | None = None  # (F, 105, 185) pad sources only
    pad_to_world: np.ndarray | None = None  # (4, 4): pad frame (x along 185 columns, y along 105 rows, z up)
    extra: dict = field(default_factory=dict)
    # Further hands in the scene (e.g. ARCTIC's second hand), each with its own labels.
    other_hands: list[SynthHand] = field(default_factory=list)

    @property
    def num_frames(self) -> int:
        return int(self.hand.global_orient.shape[0])
