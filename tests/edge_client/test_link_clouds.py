"""Semantic clouds on the link: behind percepts and status, never while disconnected or backlogged,
one cloud slot (a newer cloud replaces an unsent one)."""

from __future__ import annotations

import asyncio
import time

from edge_fake_backend import FakeBackend, wait_until
from edge_samples import INTRINSICS, person

from api.messages import Hello, Percepts, SemanticCloud
from edge_client.link import SensorLink
from edge_client.settings import Settings

TOKEN = "secret-token"


def cloud(frame_index: int, n_parts: int = 2) -> list[SemanticCloud]:
    return [SemanticCloud(frame_index=frame_index, capture_time_s=time.time(), xyz_q=[[i, 2 * i, 1000]] * 50,
                          class_ids=[[0, 1, 2]] * 50, class_prob_q=[[200, 30, 10]] * 50) for i in range(n_parts)]


def test_clouds_go_behind_percepts_and_are_dropped_rather_than_queued() -> None:
    async def scenario() -> None:
        backend = FakeBackend(token=TOKEN)
        await backend.start()
        link = SensorLink(Settings(server_url=backend.url, sensor_id="cam_0", token=TOKEN, backoff_initial_s=0.02),
                          Hello(sensor_id="cam_0", intrinsics=INTRINSICS))
        assert not link.send_cloud(cloud(0))  # not connected: dropped, not buffered
        task = asyncio.create_task(link.run())
        await wait_until(lambda: link.connected, what="handshake")
        # Percepts waiting: the cloud is dropped, the percepts go.
        link.send_percepts(Percepts(frame_index=1, capture_time_s=time.time(), persons=[person(1)]))
        assert not link.send_cloud(cloud(1))
        await wait_until(lambda: link.stats.percepts_sent == 1, what="percepts")
        # Two clouds before the send loop runs: the newer one replaces the older; a percept queued
        # after them still goes first.
        assert link.send_cloud(cloud(2)) and link.send_cloud(cloud(3))
        link.send_percepts(Percepts(frame_index=4, capture_time_s=time.time(), persons=[person(4)]))
        await wait_until(lambda: link.stats.clouds_sent == 1, what="cloud")
        link.stop("test over")
        await asyncio.wait_for(task, 5.0)
        await backend.stop()

        kinds = [(type(r.message).__name__, r.message.frame_index) for r in backend.received
                 if isinstance(r.message, Percepts | SemanticCloud)]
        assert kinds == [("Percepts", 1), ("Percepts", 4), ("SemanticCloud", 3), ("SemanticCloud", 3)]
        assert link.stats.clouds_dropped == 3  # disconnected, backlogged, replaced
        assert link.stats.cloud_bytes_up == sum(r.size_bytes for r in backend.received
                                                if isinstance(r.message, SemanticCloud))

    asyncio.run(scenario())
