"""What the ContactPose release states, said once: its layout names, cameras, objects, official splits, the MANO
fits' conventions and the published hand-contact transfer rule (../shared/formats/contactpose.md).

Everything here is read from the release's own code or documentation (facebookresearch/ContactPose,
samarth-robo/ContactPose-ML); where the note marks a fact as inferred, the comment says so and the converter
checks it on the data.
"""
from __future__ import annotations

import numpy as np

# ---------------------------------------------------------------- layout (scripts/download_data.py, dataset.py)
GRASPS_DIR = "contactpose_data"  # data/contactpose_data/full<P>_<intent>/<object>/
OBJECT_MODELS_DIR = "object_models"  # data/object_models/<object>.ply, millimetres
SESSION_PATTERN = r"^full(\d+)_(use|handoff)$"
INTENTS = ("use", "handoff")
SPECIAL_FOLDERS = ("hands", "palm_print")  # not grasps of an object: no hand pose / no contact map
ANNOTATIONS = "annotations.json"
IMAGE_DIR = "images_full"  # images_full/<camera>/color/frame%03d.png
OBJECT_NAMES = (
    "apple", "banana", "binoculars", "bowl", "camera", "cell_phone", "cup", "door_knob", "eyeglasses",
    "flashlight", "hammer", "headphones", "knife", "light_bulb", "mouse", "mug", "pan", "ps_controller",
    "scissors", "stapler", "toothbrush", "toothpaste", "utah_teapot", "water_bottle", "wine_glass",
)


def color_image_name(frame: int) -> str:
    """Frame i of every camera is frame%03d.png, i in range(len(annotations['frames'])) (dataset.py)."""
    return f"frame{frame:03d}.png"


def mano_fits_name(num_pca: int) -> str:
    return f"mano_fits_{num_pca}.json"


def contact_map_name(object_name: str) -> str:
    return f"{object_name}.ply"  # in the grasp folder, metres (inferred from how every user reads it)


def object_model_name(object_name: str) -> str:
    return f"{object_name}.ply"  # in object_models/, millimetres


# ---------------------------------------------------------------- cameras (utilities/misc.py get_A, dataset.py)
CAMERAS = ("kinect2_left", "kinect2_middle", "kinect2_right")
SENSOR_SIZE = (960, 540)  # (W, H) of the unrotated sensor image K is for, unless K holds width/height
# Stored PNGs: the middle camera keeps the sensor's orientation (rotated 180 degrees), left and right are
# stored transposed (540 x 960). The projection of the code is P = A K cTo with the flips of get_A, which use
# W and H (not W - 1, H - 1): u' = H - v, v' = u (left); u' = v, v' = W - u (right); u' = W - u, v' = H - v
# (middle). Written as a standard pinhole of the stored image: A K = K' Rc with Rc a proper rotation.
ROTATED_CAMERAS = ("kinect2_left", "kinect2_right")


def stored_size(camera: str, sensor: tuple[int, int] = SENSOR_SIZE) -> tuple[int, int]:
    """(width, height) of the PNG the release stores for this camera."""
    w, h = sensor
    return (h, w) if camera in ROTATED_CAMERAS else (w, h)


def stored_camera(camera: str, fx: float, fy: float, cx: float, cy: float,
                  sensor: tuple[int, int] = SENSOR_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """(K' (3, 3), Rc (3, 3)) of the stored image: a point X in the sensor camera's frame projects to the stored
    pixel K' Rc X, exactly as the release's A K X does (A from get_A with the same W and H)."""
    w, h = sensor
    if camera == "kinect2_left":
        K = [[fy, 0, h - cy], [0, fx, cx], [0, 0, 1]]
        R = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    elif camera == "kinect2_right":
        K = [[fy, 0, cy], [0, fx, w - cx], [0, 0, 1]]
        R = [[0, 1, 0], [-1, 0, 0], [0, 0, 1]]
    elif camera == "kinect2_middle":
        K = [[fx, 0, w - cx], [0, fy, h - cy], [0, 0, 1]]
        R = [[-1, 0, 0], [0, -1, 0], [0, 0, 1]]
    else:
        raise ValueError(f"unknown ContactPose camera {camera!r}; expected one of {', '.join(CAMERAS)}")
    return np.asarray(K, np.float64), np.asarray(R, np.float64)


FPS = 30.0  # Kinect v2 colour rate (inferred: the release states no frame rate); only used for timestamp_ns

# ---------------------------------------------------------------- MANO fits (dataset.py mano_params, misc.py)
DEFAULT_MANO_FITS = 15  # the loader's mano_pose_params; six files per grasp, which N besides 15 is not stated
HANDS = ("left", "right")  # index 0 = left, 1 = right, in annotations.json 'hands' and in mano_fits_<N>.json
# ContactPose's fits were made with the official MANO code and the left file as released (no shapedirs fix).
LEFT_MODEL = "as-released"

# ---------------------------------------------------------------- hand contact (hand_contact_prob.py, misc.py)
TEXTURE_A = 0.05  # texture_proc: observed minimum -> 0.05, maximum -> 0.95
TRANSFER_THRESHOLD = 0.4  # object points with texture_proc value >= this are in contact
TRANSFER_RADIUS_M = 15e-3  # open3d search_hybrid_vector_3d radius over the MANO vertices ...
TRANSFER_MAX_NEIGHBOURS = 10  # ... and its max_nn: each object point marks at most 10 MANO vertices
CONTACT_RULES = ("transfer", "distance")

# ---------------------------------------------------------------- official splits (ContactPose-ML train_test_splits.py)
# split_objects and split_participants of the `mesh` branch: train = everything else. There is no val split.
TEST_OBJECTS = ("mug", "pan", "wine_glass")
TEST_PARTICIPANTS = (5, 15, 25, 35, 45)
PROTOCOLS = ("objects", "participants")
SPLITS = ("train", "test")


def official_split(protocol: str, participant: int, object_name: str) -> str:
    """'train' | 'test' of a grasp under one of the official protocols (split_objects, split_participants)."""
    if protocol == "objects":
        return "test" if object_name in TEST_OBJECTS else "train"
    if protocol == "participants":
        return "test" if participant in TEST_PARTICIPANTS else "train"
    raise ValueError(f"unknown ContactPose split protocol {protocol!r}; expected one of {', '.join(PROTOCOLS)}")


LICENCE = {"name": "ContactPose: code MIT, data MIT; 3D object models under per-model licences (licenses.json)",
           "url": "https://contactpose.cc.gatech.edu/", "redistribution": "allowed",
           "note": "the release's README puts all data but the 3D object models under MIT; this store holds no object "
                   "model, only MANO parameters (posing them needs your own MANO files)"}
