"""A tiny in-test backend speaking the sensor socket protocol (not the real server/).

It checks the bearer token, answers the hello, records every frame it receives (decoded, with
its frame kind and size) and answers each Percepts with one Feedback, like the trivial pipeline.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from api.codec import decode, encode
from api.messages import Encoding, Error, ErrorCode, Feedback, Hello, HelloAck, Percepts

PATH_PREFIX = "/api/v1/sensors/"
PATH_SUFFIX = "/stream"


@dataclass
class Received:
    sensor_id: str
    message: Any
    text_frame: bool
    size_bytes: int


@dataclass
class FakeBackend:
    token: str = "secret-token"
    refuse: ErrorCode | None = None  # answer every hello with this error, then close
    force_encoding: Encoding | None = None
    send_feedback: bool = True
    error_after_first_percepts: bool = False
    received: list[Received] = field(default_factory=list)
    connections: int = 0
    bytes_received: int = 0
    bytes_sent: int = 0
    port: int = 0
    _server: Server | None = None

    async def start(self, port: int = 0) -> int:
        self._server = await serve(self._handle, "127.0.0.1", port, compression=None)
        self.port = next(iter(self._server.sockets)).getsockname()[1]
        return self.port

    async def stop(self) -> None:
        assert self._server is not None
        self._server.close()
        await self._server.wait_closed()
        self._server = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def messages(self, cls: type) -> list[Any]:
        return [r.message for r in self.received if isinstance(r.message, cls)]

    async def _send(self, ws: ServerConnection, payload: str | bytes) -> None:
        self.bytes_sent += len(payload.encode() if isinstance(payload, str) else payload)
        await ws.send(payload)

    async def _handle(self, ws: ServerConnection) -> None:
        self.connections += 1
        path = ws.request.path if ws.request is not None else ""
        sensor_id = path.removeprefix(PATH_PREFIX).removesuffix(PATH_SUFFIX)
        auth = ws.request.headers.get("Authorization") if ws.request is not None else None
        try:
            raw = await ws.recv()
            self._record(sensor_id, raw)
            hello = decode(raw)
            assert isinstance(hello, Hello)
            if auth != f"Bearer {self.token}":
                refusal = Error(code=ErrorCode.forbidden, detail="bad token")
                await self._send(ws, encode(refusal, Encoding.json))
                return
            if self.refuse is not None:
                await self._send(ws, encode(Error(code=self.refuse, detail="refused by test"), Encoding.json))
                return
            encoding = self.force_encoding or hello.encoding
            ack = HelloAck(sensor_id=sensor_id, encoding=encoding, server_time_s=time.time(),
                           max_message_bytes=2**20)
            await self._send(ws, encode(ack, Encoding.json))
            frameset = 0
            async for raw in ws:
                msg = self._record(sensor_id, raw)
                if isinstance(msg, Percepts):
                    if self.error_after_first_percepts and frameset == 0:
                        err = Error(code=ErrorCode.invalid, detail="test error", field="persons",
                                    message_type="percepts")
                        await self._send(ws, encode(err, encoding))
                    if self.send_feedback:
                        fb = Feedback(frameset_id=frameset, capture_time_s=msg.capture_time_s + 1 / 30,
                                      source_capture_time_s=msg.capture_time_s, server_time_s=time.time(),
                                      persons=[])
                        await self._send(ws, encode(fb, encoding))
                    frameset += 1
        except ConnectionClosed:
            pass

    def _record(self, sensor_id: str, raw: str | bytes) -> Any:
        size = len(raw.encode() if isinstance(raw, str) else raw)
        self.bytes_received += size
        msg = decode(raw)
        self.received.append(Received(sensor_id, msg, isinstance(raw, str), size))
        return msg


async def wait_until(condition: Callable[[], bool], timeout_s: float = 5.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.01)
