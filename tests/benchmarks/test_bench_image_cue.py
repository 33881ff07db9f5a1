"""benchmarks/bench_image_cue.py: the pixel-colour probe that docs/training.md cites."""
import importlib.util
from pathlib import Path

import cv2
import numpy as np

BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"


def _bench():
    spec = importlib.util.spec_from_file_location("bench_image_cue", BENCHMARKS / "bench_image_cue.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _lab(rgb) -> np.ndarray:
    return cv2.cvtColor(np.uint8([[rgb]]), cv2.COLOR_RGB2Lab)[0, 0].astype(np.float32) / 255.0


def test_a_vertex_on_a_pale_patch_reads_its_colour_against_the_hands_median():
    bench = _bench()
    grey, white = (90, 90, 90), (250, 250, 250)
    image = np.full((30, 40, 3), grey, np.uint8)
    image[10:21, 15:26] = white  # an 11x11 pale patch around pixel (20, 15)
    K = np.array([[100.0, 0, 20], [0, 100.0, 15], [0, 0, 1]])
    verts = np.array([[0.0, 0, 1.0],  # projects to (20, 15), the patch's centre
                      [-0.15, -0.1, 1.0], [0.15, 0.1, 1.0], [-0.15, 0.1, 1.02],  # grey corners
                      [1.0, 0, 1.0],  # projects to x = 120, outside the frame
                      [0.0, 0, -1.0]])  # behind the camera
    out = bench.pixel_colours(image, verts, K)
    assert out.shape == (6, bench.COLOUR_FEATURES)
    pale = _lab(white) - _lab(grey)
    np.testing.assert_allclose(out[0, 0:3], pale, atol=1e-4)  # 3x3 mean, all inside the patch
    np.testing.assert_allclose(out[0, 3:6], pale, atol=1e-4)  # 9x9 mean, all inside the patch
    np.testing.assert_allclose(out[1:4, 0:6], 0, atol=1e-4)  # the median is the grey skin
    np.testing.assert_array_equal(out[:, 7], [1, 1, 1, 1, 0, 0])
    np.testing.assert_allclose(out[:, 6], (verts[:, 2] - np.median(verts[:, 2])) * 50)


def _rows(colour_decides: bool, seed: int = 0):
    """8 sequences of 20 frames, 4 vertices; contact is the sign of the first colour feature or random."""
    rng = np.random.default_rng(seed)
    n, v = 160, 4
    colour = rng.normal(size=(n, v, 8)).astype(np.float32)
    contact = colour[..., 0] > 0.3 if colour_decides else rng.uniform(size=(n, v)) < 0.38
    return {"x": rng.normal(size=(n, 3 * v)).astype(np.float32), "contact": contact, "valid": np.ones((n, v), bool),
            "left": np.zeros(n, bool), "sequence": np.repeat(np.arange(8), 20), "colour": colour}


def test_the_probe_finds_evidence_in_the_colour_only_where_there_is_some():
    bench = _bench()
    rest = np.zeros((4, 3), np.float32)
    told = {k: bench.f1(c) for k, c in bench.probe_source(_rows(True), rest, steps=400).items()}
    assert told["pose+colour"] > 0.9 and told["pose"] < 0.6, told
    noise = {k: bench.f1(c) for k, c in bench.probe_source(_rows(False), rest, steps=400).items()}
    assert noise["pose+colour"] < 0.6 and noise["pose"] < 0.6, noise

