"""What the PressureVisionDB release states, said once: its folds and their participants, the actions PV never
trains on, PV's hand-side rule, the Sensel pad's count conversion, the image size PV's reader assumes, the
licence, and the bounds a raw value of a hand at the pad keeps (the converter and the synthetic writer read
them from here)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hope_data.errors import HopeError
from hope_data.hand_estimates import LEFT_MODEL as ESTIMATES_LEFT_MODEL

# PVDB ships no hand pose: its MANO is a reconstructor's estimate set, whose betas belong to the
# reconstructors' left model (hope_data.hand_estimates.LEFT_MODEL, "fixed"); every posing here uses it.
LEFT_MODEL = ESTIMATES_LEFT_MODEL
COUNTS_PER_NEWTON = 1736.0
SENSEL_PITCH_M = 0.00125
IMAGE_SIZE = (1920, 1080)  # PV's reader assumes it instead of reading it
MAX_METADATA_BYTES = 1 << 20  # a sequence's metadata.json is a few KB
KPA_TO_COUNTS = COUNTS_PER_NEWTON * SENSEL_PITCH_M ** 2 * 1000.0  # 2.7125 counts per kPa (PV's conversion)
KPA_PER_COUNT = 1.0 / COUNTS_PER_NEWTON / SENSEL_PITCH_M ** 2 / 1000.0  # its inverse, as PV computes it
MAX_PLAUSIBLE_KPA = 10_000.0  # 10 MPa on one sensel: far above a hand on the pad, far below garbage
MAX_JPEG_BYTES = 64 << 20  # a 1920x1080 JPEG is well under 2 MB
CONTACT_KPA = 1.0
EXCLUDE_ACTIONS = ("type_sentence", "calibration", "type_ipad")
SPLIT_OF_FOLDER = {"train_fold_1": "train", "train_fold_2": "train", "train_fold_3": "train",
                   "train_fold_4": "train", "val_fold_5": "val", "test": "test"}
FOLD_PARTICIPANTS = {
    "test": "9010_cray_crane 9011_pug_rahl 9014_jean_anthony 9019_eden_lawrence 9025_patricia_petty 9036_dellie_roy",
    "train_fold_1": "9002_gwydion_black 9009_murlynd_rune 9017_charles_gibson 9023_alec_ben 9029_cassie_fitzgerald "
                    "9034_evard_dresden",
    "train_fold_2": "9003_julian_case 9012_archie_mccullough 9018_winifer_dee 9024_leanardo_mcdaniel "
                    "9030_haley_rosmerta 9035_griselda_hollow",
    "train_fold_3": "9006_jane_fox 9013_john_archer 9020_nystul_baxter 9026_beth_kane 9031_rhys_gibbs 9037_jasmine_meyers",
    "train_fold_4": "9007_mustrum_buchanan 9015_kovertol_potter 9021_owen_osullivan 9027_mason_beck 9032_emily_wallace "
                    "9038_lottie_shaw",
    "val_fold_5": "9008_beryl_cabric 9016_frankie_brady 9022_herbert_stokes 9028_bailey_larson 9033_rowan_burch "
                  "9039_tiana_gordon",
}
FOLD_OF_PARTICIPANT = {p: fold for fold, names in FOLD_PARTICIPANTS.items() for p in names.split()}
# PV's sequence_to_handedness special cases: (left, right) hands present.
SPECIAL_SIDES = {"type_sentence_5x_left": (True, True), "type_sentence_5x_right": (True, True),
                 "type_sentence_5x_both": (True, True), "type_sentence_5x_both(2)": (True, True),
                 "type_ipad_5x_both": (True, False), "type_ipad_5x_both(2)": (False, True)}
LICENCE = {"name": "PressureVisionDB terms (see the PressureVision repository)",
           "url": "https://github.com/facebookresearch/PressureVision", "redistribution": "unknown",
           "note": "Pseudonymised participants; check the dataset's terms before sharing derived stores."}

# An estimate frame beyond these is not a hand at the pad (PVDB cameras are ~0.6 m away): it is
# masked like a missing one. Generous on purpose: they catch garbage, not inaccuracy.
MAX_WRIST_DISTANCE_M = 5.0
MIN_WRIST_DEPTH_M = 0.05
MAX_ABS_BETA = 10.0
MAX_ROTVEC_RAD = 4 * np.pi


def counts_to_kpa(counts: np.ndarray) -> np.ndarray:
    """Raw Sensel counts -> kPa, as PV converts them (counts per newton, 1.25 mm sensels)."""
    return np.asarray(counts, dtype=np.float64) / COUNTS_PER_NEWTON / SENSEL_PITCH_M ** 2 / 1000.0


def sequence_side(relative: str, where: str | Path | None = None) -> str:
    """The one hand of a PVDB sequence, from its path relative to the data root
    (`<split>/<participant>/<sequence>`; a bare sequence name works too).

    Searched as PV's `sequence_to_handedness` searches (substrings, case as written): the sequence
    folder's name first (PV's special cases, then 'left' / 'right'), then, when the name has
    neither, the whole relative path (the side may sit in a parent folder's name). Unlike PV, which
    takes 'left' whenever both appear, a name (or, for a name without a side, a path) holding both
    is refused, and so is a two-hand special case. HopeError naming `where` (default: the path).
    """
    parts = [p for p in str(relative).replace("\\", "/").split("/") if p]
    name, path = (parts[-1] if parts else ""), "/".join(parts)
    label = where if where is not None else path
    if name in SPECIAL_SIDES:
        left, right = SPECIAL_SIDES[name]
        if left and right:
            raise HopeError(f"{label}: sequence folder name {name!r} is a two-hand sequence in PV's special cases; "
                            "tracks hold one hand; skipped")
        return "left" if left else "right"
    for scope, text in (("sequence folder name", name), ("path", path)):
        found = [side for side in ("left", "right") if side in text]
        if len(found) == 2:
            raise HopeError(f"{label}: {scope} {text!r} holds both 'left' and 'right'; the hand side is ambiguous; "
                            "skipped")
        if found:
            return found[0]
    raise HopeError(f"{label}: no hand side in the sequence folder name {name!r} nor in its path {path!r} (PV names "
                    "contain 'left' or 'right'); skipped")
