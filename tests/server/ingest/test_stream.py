"""The sensor socket against a live uvicorn on loopback, with the `websockets` client."""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from server_factories import hello, percepts, pose
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed

from api.codec import decode, encode
from api.messages import Encoding, Error, ErrorCode, Feedback, HelloAck, SensorStatus
from server.main import LiveServer
from server.settings import Settings

# How long a wait for a message the server owes may take before the test calls it lost: a liveness guard,
# not a speed bound (every wait here expects its message). At 5 s, the restart test lost its first
# feedback on this 2-core machine while a benchmark held both cores.
TIMEOUT_S = 30.0


@pytest.fixture
def live(server_settings: Settings) -> Iterator[LiveServer]:
    with LiveServer(server_settings) as server:
        yield server


def register(server: LiveServer, sensor_id: str) -> str:
    r = httpx.post(f"{server.base_url}/api/v1/sensors", json={"sensor_id": sensor_id},
                   headers={"Authorization": f"Bearer {server.settings.admin_token}"})
    assert r.status_code == 201, r.text
    return r.json()["token"]


def sensors(server: LiveServer) -> dict[str, dict[str, Any]]:
    return {s["sensor_id"]: s for s in httpx.get(f"{server.base_url}/api/v1/sensors").json()}


def stream_url(server: LiveServer, sensor_id: str, token: str | None = None) -> str:
    url = f"{server.ws_url}/api/v1/sensors/{sensor_id}/stream"
    return f"{url}?token={token}" if token else url


async def open_sensor(server: LiveServer, sensor_id: str, token: str,
                      encoding: Encoding = Encoding.json) -> ClientConnection:
    ws = await connect(stream_url(server, sensor_id),
                       additional_headers={"Authorization": f"Bearer {token}"}, max_size=None)
    await ws.send(encode(hello(sensor_id, encoding), Encoding.json))
    ack = decode(await asyncio.wait_for(ws.recv(), TIMEOUT_S))
    assert isinstance(ack, HelloAck) and ack.encoding is encoding and ack.sensor_id == sensor_id
    return ws


async def next_of(ws: ClientConnection, kind: type) -> Any:
    """The next message of a type, skipping others (feedback keeps flowing meanwhile)."""
    deadline = time.monotonic() + TIMEOUT_S
    while True:
        message = decode(await asyncio.wait_for(ws.recv(), deadline - time.monotonic()))
        if isinstance(message, kind):
            return message


async def refused(url: str, first_frame: str | bytes, headers: dict[str, str] | None = None) -> Error:
    """Send one frame as the hello; expect an Error and then the server closing the socket."""
    async with connect(url, additional_headers=headers or {}) as ws:
        await ws.send(first_frame)
        error = decode(await asyncio.wait_for(ws.recv(), TIMEOUT_S))
        with pytest.raises(ConnectionClosed):
            await asyncio.wait_for(ws.recv(), TIMEOUT_S)
        assert isinstance(error, Error)
        return error


def test_hello_ack_in_both_encodings_and_feedback_per_frameset(live: LiveServer) -> None:
    ta, tb = register(live, "a"), register(live, "b")

    async def main() -> None:
        a = await open_sensor(live, "a", ta, Encoding.json)
        b = await open_sensor(live, "b", tb, Encoding.msgpack)
        frameset_ids = []
        t0 = time.time()
        for k in range(5):
            t = t0 + k / 30  # 30 Hz capture clock, sent as fast as the loop goes
            await a.send(encode(percepts(k, t, n_persons=2), Encoding.json))
            await b.send(encode(percepts(k, t + 0.001), Encoding.msgpack))
            fa = await next_of(a, Feedback)
            raw_b = await asyncio.wait_for(b.recv(), TIMEOUT_S)
            assert isinstance(raw_b, bytes)  # msgpack socket gets binary frames
            fb = decode(raw_b)
            assert isinstance(fb, Feedback) and fb.frameset_id == fa.frameset_id
            assert fa.source_capture_time_s == pytest.approx(t, abs=1e-6) and fa.persons == []
            assert fa.capture_time_s == pytest.approx(t + 0.10, abs=1e-6)  # default pipeline delay
            frameset_ids.append(fa.frameset_id)
        assert frameset_ids == sorted(set(frameset_ids))
        await b.send(encode(SensorStatus(fps=29.5, feedback_delay_s=0.04), Encoding.msgpack))
        t = t0 + 5 / 30
        await b.send(encode(percepts(5, t), Encoding.msgpack))
        fb = decode(await asyncio.wait_for(b.recv(), TIMEOUT_S))
        assert fb.capture_time_s == pytest.approx(t + 0.04, abs=1e-6)  # predicted by the reported delay
        frameset_ids.append(fb.frameset_id)
        await asyncio.sleep(1.2)  # a falls silent; b's next view is not held back waiting for it
        await b.send(encode(percepts(6, t + 1.2), Encoding.msgpack))
        fb = decode(await asyncio.wait_for(b.recv(), TIMEOUT_S))
        assert isinstance(fb, Feedback) and fb.frameset_id > frameset_ids[-1]
        info = sensors(live)
        assert info["a"]["connected"] and info["a"]["encoding"] == "json"
        assert info["b"]["encoding"] == "msgpack" and info["b"]["fps_reported"] == 29.5
        assert info["b"]["feedback_delay_s"] == 0.04
        assert info["a"]["percepts_total"] == 5 and info["b"]["percepts_total"] == 7
        assert info["a"]["bytes_down_per_s"] > 0 and info["b"]["bytes_up_per_s"] > 0
        assert info["a"]["latency_ms"] is not None
        scene = httpx.get(f"{live.base_url}/api/v1/scene").json()
        assert scene["frameset_id"] == fb.frameset_id and scene["sensors_in_frameset"] == ["b"]
        cams = httpx.get(f"{live.base_url}/api/v1/cameras").json()
        assert [c["sensor_id"] for c in cams] == ["a", "b"] and cams[0]["intrinsics"]["width_px"] == 640
        await a.close()
        await b.close()
        await asyncio.sleep(0.1)
        assert not sensors(live)["a"]["connected"]

    asyncio.run(main())


def test_bad_input_gets_specific_errors_and_the_socket_keeps_working(live: LiveServer) -> None:
    ta, tb = register(live, "a"), register(live, "b")

    async def main() -> None:
        a = await open_sensor(live, "a", ta, Encoding.json)
        b = await open_sensor(live, "b", tb, Encoding.msgpack)
        good = percepts(0, time.time()).model_dump(mode="json")
        nan = json.dumps({**good, "capture_time_s": float("nan")})
        short = json.loads(json.dumps(good))
        short["persons"][0]["uv_px"] = short["persons"][0]["uv_px"][:16]
        cases: list[tuple[str | bytes, ErrorCode, str | None]] = [
            (nan, ErrorCode.invalid, "capture_time_s"),
            (json.dumps(short), ErrorCode.invalid, "persons.0.uv_px"),
            ("x" * (live.settings.max_message_bytes + 10), ErrorCode.too_large, None),
            (b"\xc1\xff garbage", ErrorCode.malformed, None),
            ("{not json", ErrorCode.malformed, None),
            (encode(hello("a"), Encoding.json), ErrorCode.unexpected, None),
            (json.dumps({**good, "protocol_version": 7}), ErrorCode.unsupported_version, "protocol_version"),
        ]
        t0 = time.time()
        for k, (payload, code, field) in enumerate(cases):
            await a.send(payload)
            error = await next_of(a, Error)
            assert error.code is code, (k, error)
            if field is not None:
                assert error.field == field, (k, error)
            # b streams on, unaffected, and gets its feedback
            await b.send(encode(percepts(k, t0 + k / 30), Encoding.msgpack))
            assert isinstance(decode(await asyncio.wait_for(b.recv(), TIMEOUT_S)), Feedback)
        await a.send(encode(percepts(99, t0 + 1.0), Encoding.json))  # same socket still works
        assert (await next_of(a, Feedback)).source_capture_time_s > 0
        info = sensors(live)
        assert info["a"]["errors_total"] == len(cases) and info["a"]["connected"]
        assert info["a"]["last_error"].startswith("unsupported_version")
        assert info["b"]["errors_total"] == 0 and info["b"]["percepts_total"] == len(cases)
        await a.close()
        await b.close()

    asyncio.run(main())


def test_hello_refusals_name_the_problem_and_close(live: LiveServer) -> None:
    ta, tb = register(live, "a"), register(live, "b")

    async def main() -> None:
        ok = encode(hello("a"), Encoding.json)
        assert isinstance(ok, str)
        auth = {"Authorization": f"Bearer {ta}"}
        e = await refused(stream_url(live, "ghost", ta), encode(hello("ghost"), Encoding.json))
        assert e.code is ErrorCode.unknown_sensor
        e = await refused(stream_url(live, "a"), ok, {"Authorization": f"Bearer {tb}"})
        assert e.code is ErrorCode.forbidden  # b's token cannot open a's stream
        e = await refused(stream_url(live, "a"), ok)
        assert e.code is ErrorCode.forbidden  # no token at all
        e = await refused(stream_url(live, "b", ta), encode(hello("a"), Encoding.json))
        assert e.code is ErrorCode.forbidden and e.field == "sensor_id"  # publishing as another sensor
        v2 = json.dumps({**json.loads(ok), "protocol_version": 2, "new_field": 1})
        e = await refused(stream_url(live, "a"), v2, auth)
        assert e.code is ErrorCode.unsupported_version and "1" in e.detail and "2" in e.detail
        e = await refused(stream_url(live, "a"), encode(hello("a"), Encoding.msgpack), auth)
        assert e.code is ErrorCode.unexpected
        e = await refused(stream_url(live, "a"), encode(percepts(0, 1.0), Encoding.json), auth)
        assert e.code is ErrorCode.unexpected and e.message_type == "percepts"
        bad_k = json.loads(ok)
        bad_k["intrinsics"]["K"] = [[1, 0], [0, 1]]
        e = await refused(stream_url(live, "a"), json.dumps(bad_k), auth)
        assert e.code is ErrorCode.invalid and e.field == "intrinsics.K"
        ws = await open_sensor(live, "a", ta)  # token as ?token= query works too
        await ws.close()
        async with connect(stream_url(live, "b", tb)) as q:
            await q.send(encode(hello("b"), Encoding.json))
            assert isinstance(decode(await asyncio.wait_for(q.recv(), TIMEOUT_S)), HelloAck)

    asyncio.run(main())


def test_reconnect_replaces_the_old_session(live: LiveServer) -> None:
    ta = register(live, "a")

    async def main() -> None:
        old = await open_sensor(live, "a", ta)
        new = await open_sensor(live, "a", ta)
        with pytest.raises(ConnectionClosed):
            while True:  # the old socket gets a bye and is closed
                await asyncio.wait_for(old.recv(), TIMEOUT_S)
        await old.close()
        await new.send(encode(percepts(0, time.time()), Encoding.json))
        assert isinstance(await next_of(new, Feedback), Feedback)
        assert sensors(live)["a"]["connected"]
        await new.close()

    asyncio.run(main())


def test_restart_keeps_sensors_cameras_and_calibrations(server_settings: Settings) -> None:
    admin = {"Authorization": f"Bearer {server_settings.admin_token}"}
    with LiveServer(server_settings) as first:
        token = register(first, "a")

        async def say_hello() -> None:
            ws = await open_sensor(first, "a", token)
            await ws.close()

        asyncio.run(say_hello())
        r = httpx.put(f"{first.base_url}/api/v1/cameras/a", json={"extrinsics": pose(3.0).model_dump()},
                      headers=admin)
        assert r.status_code == 200
    restarted = Settings(data_dir=server_settings.data_dir, admin_token=server_settings.admin_token)
    with LiveServer(restarted) as second:
        cam = httpx.get(f"{second.base_url}/api/v1/cameras/a").json()
        assert cam["intrinsics"]["width_px"] == 640 and cam["calibration_version"] == 1
        assert cam["extrinsics"]["T_world_camera"][0][3] == 3.0
        assert [v["active"] for v in httpx.get(f"{second.base_url}/api/v1/calibrations").json()] == [True]

        async def reconnect() -> None:
            ws = await open_sensor(second, "a", token)  # the same token still works
            await ws.send(encode(percepts(0, time.time()), Encoding.json))
            assert isinstance(await next_of(ws, Feedback), Feedback)
            await ws.close()

        asyncio.run(reconnect())
