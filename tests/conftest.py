"""Shared fixtures: the procedural stand-in MANO files (never real MANO data)."""

from __future__ import annotations

import pytest

from hope_data.mano import load_mano_arrays
from hope_data.standin import write_standin_mano


@pytest.fixture(scope="session")
def mano_dir(tmp_path_factory):
    """A directory holding stand-in MANO_RIGHT.pkl / MANO_LEFT.pkl (seed 0), written once."""
    out = tmp_path_factory.mktemp("mano_standin")
    write_standin_mano(out, seed=0)
    return out


@pytest.fixture(scope="session")
def mano_right(mano_dir):
    """`load_mano_arrays(mano_dir, "right")`, shared by the session: do not mutate its arrays."""
    return load_mano_arrays(mano_dir, "right")
