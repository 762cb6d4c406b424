"""The deterministic simulated world: people, furniture and cameras, with ground truth.

`World(scene, n_persons, seed)` gives the same people at the same place at every time t in every
process; `World.observe` turns a camera frame into top-down keypoint candidates with noise.
"""

from edge_client.sim.observe import NoiseModel, SimObservation
from edge_client.sim.scenes import Scene, Seat, SimCamera
from edge_client.sim.world import World

__all__ = ["NoiseModel", "Scene", "Seat", "SimCamera", "SimObservation", "World"]
