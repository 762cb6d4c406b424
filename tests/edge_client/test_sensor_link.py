"""SensorLink against a tiny in-test websockets backend: handshake, feedback, reconnect, buffer."""

from __future__ import annotations

import asyncio
import random
import time

import pytest
from edge_fake_backend import FakeBackend, wait_until
from edge_samples import INTRINSICS, free_port, person

from api.messages import Bye, Encoding, ErrorCode, Feedback, Hello, Percepts, SensorStatus
from edge_client.link import SensorLink
from edge_client.settings import Settings

TOKEN = "secret-token"


def settings(url: str, **kw: object) -> Settings:
    base: dict[str, object] = {"server_url": url, "sensor_id": "cam_0", "token": TOKEN,
                               "backoff_initial_s": 0.02, "backoff_max_s": 0.2}
    return Settings(**{**base, **kw})


def hello() -> Hello:
    return Hello(sensor_id="cam_0", intrinsics=INTRINSICS)


def percepts(i: int, capture_time_s: float | None = None) -> Percepts:
    t = time.time() if capture_time_s is None else capture_time_s
    return Percepts(frame_index=i, capture_time_s=t, persons=[person(i)])


def frame_indices(backend: FakeBackend) -> list[int]:
    return [p.frame_index for p in backend.messages(Percepts)]


async def stop_link(link: SensorLink, task: asyncio.Task[None]) -> None:
    link.stop("test over")
    await asyncio.wait_for(task, 5.0)


@pytest.mark.parametrize("encoding", [Encoding.json, Encoding.msgpack])
def test_handshake_percepts_and_feedback_in_both_encodings(encoding: Encoding) -> None:
    async def scenario() -> None:
        backend = FakeBackend(token=TOKEN)
        await backend.start()
        arrivals: list[tuple[Feedback, float]] = []
        link = SensorLink(settings(backend.url, encoding=encoding), hello(),
                          on_feedback=lambda fb, t: arrivals.append((fb, t)))
        task = asyncio.create_task(link.run())
        await wait_until(lambda: link.connected, what="handshake")
        assert link.encoding is encoding
        for i in range(5):
            link.send_percepts(percepts(i))
        link.send_status(SensorStatus(fps=30.0, buffered=0))
        await wait_until(lambda: len(arrivals) == 5, what="feedback")
        await wait_until(lambda: backend.messages(SensorStatus), what="status")
        await stop_link(link, task)
        await backend.stop()

        first = backend.received[0]
        assert isinstance(first.message, Hello) and first.text_frame, "hello always goes as a JSON text frame"
        assert first.message.encoding is encoding
        assert first.sensor_id == "cam_0"
        later = [r for r in backend.received[1:]]
        assert all(r.text_frame is (encoding is Encoding.json) for r in later), "negotiated encoding used"
        assert frame_indices(backend) == [0, 1, 2, 3, 4]
        sent = backend.messages(Percepts)
        assert all(p.sent_time_s >= p.capture_time_s for p in sent), "stamped when put on the socket"
        assert sent[0].persons[0] == person(0) or encoding is Encoding.msgpack  # float16 in msgpack
        assert [fb.source_capture_time_s for fb, _ in arrivals] == [p.capture_time_s for p in sent]
        assert all(t >= fb.source_capture_time_s for fb, t in arrivals)
        assert isinstance(backend.received[-1].message, Bye)
        assert link.stats.percepts_sent == 5 and link.stats.feedback_received == 5
        assert link.stats.bytes_up == backend.bytes_received
        assert link.stats.bytes_down == backend.bytes_sent
        assert link.stats.connects == 1

    asyncio.run(scenario())


def test_server_may_choose_another_encoding() -> None:
    async def scenario() -> None:
        backend = FakeBackend(token=TOKEN, force_encoding=Encoding.json)
        await backend.start()
        link = SensorLink(settings(backend.url, encoding=Encoding.msgpack), hello())
        task = asyncio.create_task(link.run())
        await wait_until(lambda: link.connected)
        assert link.encoding is Encoding.json
        link.send_percepts(percepts(0))
        await wait_until(lambda: frame_indices(backend) == [0])
        assert backend.received[-1].text_frame
        await stop_link(link, task)
        await backend.stop()

    asyncio.run(scenario())


def test_reconnects_after_the_server_goes_away_and_delivers_the_buffer() -> None:
    async def scenario() -> None:
        backend = FakeBackend(token=TOKEN)
        port = await backend.start()
        link = SensorLink(settings(backend.url, feedback_max_age_s=0.2), hello())
        task = asyncio.create_task(link.run())
        await wait_until(lambda: link.connected)
        for i in range(3):
            link.send_percepts(percepts(i))
        await wait_until(lambda: len(frame_indices(backend)) == 3)

        await backend.stop()
        await wait_until(lambda: not link.connected, what="disconnect noticed")
        for i in range(3, 8):
            link.send_percepts(percepts(i))
        await asyncio.sleep(0.3)  # several backoff rounds against a closed port
        assert link.buffered == 5
        assert link.stats.connect_failures >= 1

        await backend.start(port)
        await wait_until(lambda: len(frame_indices(backend)) == 8, what="buffered percepts delivered")
        assert frame_indices(backend) == list(range(8)), "order kept, nothing lost"
        assert link.buffered == 0
        assert link.stats.connects == 2
        assert link.stats.percepts_sent == 8 and link.stats.percepts_dropped == 0
        sent = backend.messages(Percepts)
        assert [link.was_backlogged(p.capture_time_s) for p in sent] == [False] * 3 + [True] * 5, \
            "feedback for percepts that waited out the outage is not a loop-delay sample"
        await stop_link(link, task)
        await backend.stop()

    asyncio.run(scenario())


def test_bounded_buffer_drops_the_oldest_and_counts() -> None:
    async def scenario() -> None:
        port = free_port()
        link = SensorLink(settings(f"http://127.0.0.1:{port}", buffer_max_percepts=3), hello())
        task = asyncio.create_task(link.run())
        for i in range(5):
            link.send_percepts(percepts(i))
        assert link.buffered == 3
        assert link.stats.percepts_dropped_full == 2
        backend = FakeBackend(token=TOKEN)
        await backend.start(port)
        await wait_until(lambda: len(frame_indices(backend)) == 3)
        assert frame_indices(backend) == [2, 3, 4], "the newest survive"
        await stop_link(link, task)
        await backend.stop()

    asyncio.run(scenario())


def test_stale_buffered_percepts_are_dropped_on_flush() -> None:
    async def scenario() -> None:
        port = free_port()
        link = SensorLink(settings(f"http://127.0.0.1:{port}", buffer_max_age_s=1.0), hello())
        task = asyncio.create_task(link.run())
        link.send_percepts(percepts(0, capture_time_s=time.time() - 10.0))
        link.send_percepts(percepts(1))
        backend = FakeBackend(token=TOKEN)
        await backend.start(port)
        await wait_until(lambda: len(frame_indices(backend)) == 1)
        await asyncio.sleep(0.05)
        assert frame_indices(backend) == [1]
        assert link.stats.percepts_dropped_stale == 1
        await stop_link(link, task)
        await backend.stop()

    asyncio.run(scenario())


FATAL = [ErrorCode.forbidden, ErrorCode.unknown_sensor, ErrorCode.unsupported_version]


@pytest.mark.parametrize("code", FATAL)
def test_fatal_refusal_backs_off_to_the_cap_instead_of_spinning(code: ErrorCode,
                                                              caplog: pytest.LogCaptureFixture) -> None:
    async def scenario() -> None:
        backend = FakeBackend(token=TOKEN, refuse=code)
        await backend.start()
        s = settings(backend.url, backoff_initial_s=0.01, backoff_max_s=0.4)
        link = SensorLink(s, hello(), rng=random.Random(0))
        task = asyncio.create_task(link.run())
        await asyncio.sleep(0.7)
        await stop_link(link, task)
        await backend.stop()
        # Without the cap rule, 0.01 s doubling would connect ≈ 6 times in 0.7 s; at the cap (≥ 0.2 s
        # with jitter) it is at most 4.
        assert 1 <= backend.connections <= 4
        assert link.stats.refusals == backend.connections
        assert link.stats.errors_by_code == {code.value: backend.connections}
        assert not link.connected

    with caplog.at_level("ERROR", logger="edge_client.link"):
        asyncio.run(scenario())
    assert any(code.value in r.getMessage() and "refused" in r.getMessage() for r in caplog.records)


def test_bad_token_is_refused_and_named() -> None:
    async def scenario() -> None:
        backend = FakeBackend(token="another-token")
        await backend.start()
        link = SensorLink(settings(backend.url), hello())
        task = asyncio.create_task(link.run())
        await wait_until(lambda: link.stats.refusals >= 1)
        await stop_link(link, task)
        await backend.stop()
        assert link.stats.errors_by_code.get("forbidden", 0) >= 1

    asyncio.run(scenario())


def test_errors_during_the_stream_are_counted_and_the_socket_stays() -> None:
    async def scenario() -> None:
        backend = FakeBackend(token=TOKEN, error_after_first_percepts=True)
        await backend.start()
        link = SensorLink(settings(backend.url), hello())
        task = asyncio.create_task(link.run())
        await wait_until(lambda: link.connected)
        link.send_percepts(percepts(0))
        link.send_percepts(percepts(1))
        await wait_until(lambda: link.stats.feedback_received == 2)
        assert link.stats.errors_received == 1
        assert link.stats.errors_by_code == {"invalid": 1}
        assert link.stats.connects == 1 and link.connected
        await stop_link(link, task)
        await backend.stop()

    asyncio.run(scenario())


def test_backoff_is_jittered_capped_and_reset() -> None:
    link = SensorLink(settings("http://127.0.0.1:1", backoff_initial_s=0.2, backoff_max_s=5.0), hello(),
                      rng=random.Random(1))
    delays = [link._next_delay_s(fatal=False) for _ in range(10)]
    bases = [min(5.0, 0.2 * 2**k) for k in range(10)]
    assert all(b / 2 <= d <= b for d, b in zip(delays, bases, strict=True))
    assert max(delays) <= 5.0 and delays[-1] >= 2.5
    link._attempt = 0
    assert 2.5 <= link._next_delay_s(fatal=True) <= 5.0


def test_stream_url() -> None:
    assert settings("http://h:8000").stream_url() == "ws://h:8000/api/v1/sensors/cam_0/stream"
    assert settings("https://h/base/").stream_url() == "wss://h/base/api/v1/sensors/cam_0/stream"
    assert settings("ws://h:1").stream_url() == "ws://h:1/api/v1/sensors/cam_0/stream"
    with pytest.raises(ValueError, match="server_url"):
        settings("ftp://h")
