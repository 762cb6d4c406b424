"""One sensor socket as an explicit state machine: AWAIT_HELLO → STREAMING → CLOSED.

The hello is a JSON text frame; any problem with it (version, identity, token) is answered with a
specific Error and the socket is closed. Once streaming, percepts go up and feedback comes down
concurrently (a receive loop and a send task); a bad message gets its own Error, is counted, and
the socket stays open.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from enum import Enum

from pydantic import ValidationError
from sqlalchemy.orm import Session, sessionmaker
from starlette.websockets import WebSocket, WebSocketDisconnect

from api.codec import DecodeError, decode, encode, message_type_of
from api.messages import (
    Bye,
    Encoding,
    Error,
    ErrorCode,
    Hello,
    HelloAck,
    Percepts,
    SemanticCloud,
    SensorStatus,
    _Msg,
)
from api.version import PROTOCOL_VERSION, SUPPORTED_PROTOCOL_VERSIONS
from server.auth import SensorTokenCache
from server.hub import Hub
from server.ingest.outbox import Outbox
from server.logs import kv
from server.store.cameras import get_camera_row, upsert_camera
from server.store.db import session_scope
from server.store.sensors import get_sensor, register_sensor, set_sensor_kind

log = logging.getLogger(__name__)

# WebSocket close codes (RFC 6455): policy violation for identity problems, protocol error otherwise.
CLOSE_POLICY = 1008
CLOSE_PROTOCOL = 1002
CLOSE_NORMAL = 1000


class State(Enum):
    AWAIT_HELLO = "await_hello"
    STREAMING = "streaming"
    CLOSED = "closed"


class HelloRefusedError(Exception):
    def __init__(self, error: Error, close_code: int = CLOSE_PROTOCOL) -> None:
        super().__init__(error.detail)
        self.error = error
        self.close_code = close_code


def error_from_validation(e: ValidationError, message_type: str | None) -> Error:
    """An `invalid` Error naming the first offending field, e.g. `persons.0.uv_px`."""
    first = e.errors()[0]
    loc = [str(p) for p in first["loc"]]
    if loc and loc[0] == message_type:  # the discriminated union prefixes the type tag
        loc = loc[1:]
    field = ".".join(loc) or None
    more = f" (+{e.error_count() - 1} more)" if e.error_count() > 1 else ""
    return Error(code=ErrorCode.invalid, detail=f"{field or 'message'}: {first['msg']}{more}",
                 field=field, message_type=message_type)


def decode_or_error(payload: str | bytes, max_bytes: int) -> _Msg | Error:
    """A decoded, validated message, or the Error that explains why it is refused."""
    n_bytes = payload_bytes(payload)
    if n_bytes > max_bytes:
        return Error(code=ErrorCode.too_large, detail=f"{n_bytes} bytes exceeds the limit of {max_bytes}")
    try:
        message = decode(payload)
    except DecodeError as e:
        return Error(code=ErrorCode.malformed, detail=str(e), message_type=message_type_of(payload))
    except ValidationError as e:
        return error_from_validation(e, message_type_of(payload))
    if message.protocol_version not in SUPPORTED_PROTOCOL_VERSIONS:
        return _unsupported(message.protocol_version, message.type)
    return message


def payload_bytes(payload: str | bytes) -> int:
    return len(payload) if isinstance(payload, bytes) else len(payload.encode())


def _unsupported(version: object, message_type: str | None) -> Error:
    supported = ", ".join(str(v) for v in sorted(SUPPORTED_PROTOCOL_VERSIONS))
    return Error(code=ErrorCode.unsupported_version, field="protocol_version", message_type=message_type,
                 detail=f"protocol version {version} is not supported; this server speaks {supported}")


def refusal(code: ErrorCode, detail: str, *, field: str | None = None, message_type: str | None = "hello",
            close_code: int = CLOSE_PROTOCOL) -> HelloRefusedError:
    return HelloRefusedError(Error(code=code, detail=detail, field=field, message_type=message_type),
                             close_code)


def parse_hello(payload: str | bytes, path_sensor_id: str, max_bytes: int) -> Hello:
    """The first frame as a Hello, checked before anything else is trusted.

    Raises HelloRefusedError."""
    if not isinstance(payload, str):
        raise refusal(ErrorCode.unexpected, "the first message must be a hello as a JSON text frame",
                      message_type=message_type_of(payload))
    if payload_bytes(payload) > max_bytes:
        raise refusal(ErrorCode.too_large, f"hello exceeds {max_bytes} bytes")
    try:
        raw = json.loads(payload)
    except ValueError as e:
        raise refusal(ErrorCode.malformed, f"not valid JSON: {e}", message_type=None) from None
    got = raw.get("type") if isinstance(raw, dict) else None
    if got != "hello":
        raise refusal(ErrorCode.unexpected, f"the first message must be a hello, got {got!r}",
                      message_type=got if isinstance(got, str) else None)
    # The version is checked on the raw object: another version may not even validate as a Hello.
    version = raw.get("protocol_version", PROTOCOL_VERSION)
    if version not in SUPPORTED_PROTOCOL_VERSIONS:
        raise HelloRefusedError(_unsupported(version, "hello"))
    message = decode_or_error(payload, max_bytes)
    if isinstance(message, Error):
        raise HelloRefusedError(message)
    assert isinstance(message, Hello)
    if message.sensor_id != path_sensor_id:
        raise refusal(ErrorCode.forbidden, f"hello names sensor {message.sensor_id!r} on the stream of "
                      f"{path_sensor_id!r}; a sensor may only publish as itself",
                      field="sensor_id", close_code=CLOSE_POLICY)
    return message


def admit(factory: sessionmaker[Session], hello: Hello, token: str | None, auto_register: bool,
          cache: SensorTokenCache) -> None:
    """Authenticate the sensor and record its camera. Blocking (scrypt, store).

    Raises HelloRefusedError."""
    with session_scope(factory) as session:
        row = get_sensor(session, hello.sensor_id)
        if row is None:
            if not (auto_register and token):
                raise refusal(ErrorCode.unknown_sensor, f"sensor {hello.sensor_id!r} is not registered",
                              close_code=CLOSE_POLICY)
            register_sensor(session, hello.sensor_id, hello.kind, token)
            log.info(kv("sensor_auto_registered", sensor=hello.sensor_id))
        elif not token or not cache.verify(hello.sensor_id, token, row.token_hash):
            raise refusal(ErrorCode.forbidden, "missing or wrong sensor token", close_code=CLOSE_POLICY)
        set_sensor_kind(session, hello.sensor_id, hello.kind)
        stored = get_camera_row(session, hello.sensor_id)
        if stored is not None and stored.intrinsics and stored.intrinsics != hello.intrinsics.model_dump(mode="json"):
            # the sensor's own lens (its --camera file) describes the pixels it streams, so it wins; an
            # import or PUT of other intrinsics lasts only until the sensor's next hello
            log.warning(kv("camera_intrinsics_replaced", sensor=hello.sensor_id,
                           reason="the sensor's hello carries other intrinsics than the stored ones"))
        upsert_camera(session, hello.sensor_id, hello.intrinsics, hello.extrinsics_guess)


class SensorSession:
    """Drives one accepted WebSocket through its states; the hub sees it as a SensorLink."""

    def __init__(self, ws: WebSocket, sensor_id: str, hub: Hub, token: str | None) -> None:
        self.ws = ws
        self.sensor_id = sensor_id
        self.hub = hub
        self.token = token
        self.state = State.AWAIT_HELLO
        self.encoding = Encoding.json
        self.outbox = Outbox(hub.settings.sensor_queue_len)
        self._closing: str | None = None

    # SensorLink ---------------------------------------------------------------------------------
    def send(self, message: _Msg) -> None:
        if self.state is State.STREAMING and self._closing is None:
            self.outbox.put(message)

    def close(self, reason: str) -> None:
        if self._closing is None:
            self._closing = reason
            self.outbox.put(Bye(reason=reason))

    @property
    def dropped_total(self) -> int:
        return self.outbox.dropped_total

    # state machine ------------------------------------------------------------------------------
    async def run(self) -> None:
        await self.ws.accept()
        try:
            if await self._await_hello():
                await self._stream()
        except WebSocketDisconnect:
            pass
        finally:
            if self.state is State.STREAMING:
                self.hub.detach(self.sensor_id, self)
            self.state = State.CLOSED

    async def _await_hello(self) -> bool:
        settings = self.hub.settings
        frame = await self.ws.receive()
        if frame["type"] == "websocket.disconnect":
            return False
        payload = frame.get("text") if frame.get("text") is not None else frame.get("bytes", b"")
        try:
            hello = parse_hello(payload, self.sensor_id, settings.max_message_bytes)
            await asyncio.to_thread(admit, self.hub.session_factory, hello, self.token,
                                    settings.auto_register, self.hub.token_cache)
        except HelloRefusedError as refused:
            log.info(kv("hello_refused", sensor=self.sensor_id, code=refused.error.code.value,
                        detail=refused.error.detail))
            await self.ws.send_text(encode(refused.error, Encoding.json))  # type: ignore[arg-type]
            await self.ws.close(refused.close_code, refused.error.code.value)
            return False
        self.encoding = hello.encoding
        self.hub.reload_cameras()
        ack = HelloAck(sensor_id=self.sensor_id, encoding=self.encoding, server_time_s=time.time(),
                       max_message_bytes=settings.max_message_bytes,
                       calibration_version=self.hub.calibration_version)
        await self.ws.send_text(encode(ack, Encoding.json))  # type: ignore[arg-type]
        self.state = State.STREAMING
        self.hub.attach(self.sensor_id, self, hello.encoding, hello.capabilities)
        return True

    async def _stream(self) -> None:
        sender = asyncio.create_task(self._send_loop(), name=f"send-{self.sensor_id}")
        try:
            while self._closing is None:
                frame = await self.ws.receive()
                if frame["type"] == "websocket.disconnect":
                    break
                payload = frame.get("text") if frame.get("text") is not None else frame.get("bytes", b"")
                if not self._handle(payload):
                    self.close("bye")
                    break
        finally:
            if self._closing is not None and not sender.done():
                with contextlib.suppress(TimeoutError, Exception):
                    await asyncio.wait_for(asyncio.shield(sender), timeout=1.0)
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await sender

    def _handle(self, payload: str | bytes) -> bool:
        """Act on one streamed frame; False when the sensor said bye."""
        now_s = time.time()
        message = decode_or_error(payload, self.hub.settings.max_message_bytes)
        if isinstance(message, Percepts):
            self.hub.on_percepts(self.sensor_id, message, payload_bytes(payload), now_s)
        elif isinstance(message, SemanticCloud):
            self.hub.on_cloud(self.sensor_id, message)
        elif isinstance(message, SensorStatus):
            self.hub.on_status(self.sensor_id, message)
        elif isinstance(message, Bye):
            return False
        elif isinstance(message, Error):
            self._refuse(message)
        elif isinstance(message, Hello):
            self._refuse(Error(code=ErrorCode.unexpected, message_type="hello",
                               detail="hello already received on this socket"))
        else:
            self._refuse(Error(code=ErrorCode.unexpected, message_type=message.type,
                               detail=f"{message.type!r} is a server-to-sensor message"))
        return True

    def _refuse(self, error: Error) -> None:
        self.hub.on_error(self.sensor_id, f"{error.code.value}: {error.detail}")
        log.info(kv("message_refused", sensor=self.sensor_id, code=error.code.value, field=error.field))
        self.outbox.put(error)

    async def _send_loop(self) -> None:
        while True:
            message = await self.outbox.get()
            payload = encode(message, self.encoding)
            if isinstance(payload, str):
                await self.ws.send_text(payload)
            else:
                await self.ws.send_bytes(payload)
            self.hub.on_sent(self.sensor_id, payload_bytes(payload), message)
            if isinstance(message, Bye):
                await self.ws.close(CLOSE_NORMAL)
                return
