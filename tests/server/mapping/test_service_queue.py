"""The mapper's queue: when the mapper falls behind, the oldest waiting clouds are dropped and
counted, and the newest ones are integrated."""

from __future__ import annotations

import time

import numpy as np

from api.messages import SemanticCloud
from api.semantics import FLOOR, WALL
from server.mapping.service import MappingService

WAIT_S = 60.0  # only against hanging


def _cloud(capture_time_s: float) -> SemanticCloud:
    g = np.arange(-500, 501, 100)
    X, Y = np.meshgrid(g, g)
    xyz = np.stack([X.ravel(), Y.ravel(), np.full(X.size, 2000)], -1)  # a plane 2 m ahead (mm quanta)
    return SemanticCloud(frame_index=int(capture_time_s), capture_time_s=capture_time_s, xyz_q=xyz.tolist(),
                         class_ids=[[WALL, FLOOR, 0]] * len(xyz),
                         class_prob_q=[[230, 10, 5]] * len(xyz))


def test_a_full_queue_drops_the_oldest_clouds_and_the_newest_are_integrated() -> None:
    service = MappingService(queue_len=2)  # not started yet: the mapper is "behind"
    for t in range(1, 6):
        service.submit(_cloud(float(t)), np.eye(4))
    assert service.stats.dropped == 3 and service.stats.clouds == 0
    service.start(load_latest=False)
    try:
        deadline = time.monotonic() + WAIT_S
        while service.stats.clouds < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert service.stats.clouds == 2 and service.stats.dropped == 3
        assert service.stats.last_cloud_time_s == 5.0  # clouds 4 and 5 were kept, in order
        assert service.stats.points == 2 * len(_cloud(0.0).xyz_q)
    finally:
        service.stop()
