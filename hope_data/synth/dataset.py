"""What every source's synthetic dataset is made of, whatever its layout: the splits, the videos that get a
hand reconstructor's estimates, and the description `hope-synth` prints (converters/synth_datasets.py
writes them; each source's raw-layout writer in converters/<source>/synth.py fills them)."""
from __future__ import annotations

import shlex
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from hope_data.synth import estimates_writer as est

SPLITS = ("train", "val", "test")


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


def count_splits(splits) -> dict[str, int]:
    return {s: int(sum(x == s for x in splits)) for s in SPLITS}


def camera_hand(hand, world_to_cam, mano_dir, left_model: str = "fixed") -> est.CameraHand:
    """A reconstructor's view of a world hand: its parameters in the camera frame, for the "fixed" left
    model that HaMeR, WiLoR and HaWoR fit. A left hand the source posed with the file as released is
    re-expressed with the root joint where it is (the shapes of the two left models differ; no betas
    give one the other's mesh): transl + J0(as released) - J0(fixed)."""
    if hand.side == "left" and left_model == "as-released":
        from hope_data.mano import get_layer, rest_wrist_joint

        betas = np.asarray(hand.betas, np.float64)  # the layers are cached: no MANO file read per video
        shift = (rest_wrist_joint(get_layer(mano_dir, "left", left_model="as-released"), betas)
                 - rest_wrist_joint(get_layer(mano_dir, "left", left_model="fixed"), betas))
        hand = replace(hand, transl=np.asarray(hand.transl, np.float64) + shift)
    return est.hand_in_camera(hand, np.asarray(world_to_cam, np.float64), mano_dir)
