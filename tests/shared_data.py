"""The shared benchmark data beside the repository (../shared/data): tests that need the Bonn lab
layout skip when it is absent (a clone without ../shared still runs the rest of the suite)."""

from __future__ import annotations

import pytest

from edge_client.sim import World
from edge_client.sim.scenes import default_data_dir

LAB = default_data_dir() / "bonn_lab"
# What the lab scene (intrinsics, extrinsics) and the furnished lab (the floor map) read.
LAB_FILES = ("camera_intrinsics.yaml", "camera_extrinsics_reference.yaml", "map.yaml", "map.pgm")
HAS_LAB = all((LAB / f).is_file() for f in LAB_FILES)
needs_lab = pytest.mark.skipif(not HAS_LAB, reason=f"{LAB} not present")


def lab_world(n_persons: int, seed: int) -> World:
    """The simulated 20-camera lab, or a skip of the calling test when its layout is absent."""
    if not HAS_LAB:
        pytest.skip(f"{LAB} not present")
    return World("lab", n_persons, seed)
