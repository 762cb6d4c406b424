"""The sensor's socket to the backend: hello, percepts up, feedback down, reconnect forever.

One `SensorLink` per sensor process, driven by `run()` on the daemon's event loop:

- connect to `ws(s)://host/api/v1/sensors/{id}/stream` with `Authorization: Bearer <token>`;
- send the Hello as a JSON text frame (it asks for the configured encoding), wait for HelloAck;
- then, concurrently: send percepts and status in the negotiated encoding, receive Feedback,
  FeedbackGains, Error, Notice and Bye;
- semantic clouds (about 1 Hz, large) go last: only when no status or percept waits, one cloud
  slot (a newer cloud replaces an unsent one), and none while disconnected or backlogged — a
  cloud is dropped rather than a percept delayed;
- when the socket is gone: percepts wait in a bounded buffer (oldest dropped and counted), stale
  ones are dropped on flush, and the link reconnects with capped, jittered exponential backoff.
  Fatal refusals (bad version, bad token, unknown sensor) are logged once per attempt with the
  server's reason and push the backoff straight to the cap, so a misconfigured sensor never spins.
"""

from __future__ import annotations

import asyncio
import logging
import random
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from pydantic import ValidationError
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus

from api.codec import DecodeError, decode, encode
from api.messages import (
    Bye,
    Encoding,
    Error,
    ErrorCode,
    Feedback,
    FeedbackGains,
    Hello,
    HelloAck,
    Notice,
    Percepts,
    SemanticCloud,
    SensorStatus,
    _Msg,
)
from edge_client.settings import Settings

log = logging.getLogger(__name__)

FATAL_ERROR_CODES = frozenset({ErrorCode.unsupported_version, ErrorCode.forbidden, ErrorCode.unknown_sensor})
# HTTP answers to the upgrade that retrying soon will not change (bad token, unknown sensor).
FATAL_HTTP_STATUSES = frozenset({401, 403, 404})
_MAX_FRAME_BYTES = 4 * 2**20  # feedback for 64 persons is ≈ 40 kB in JSON; anything larger is broken
_BYE_TIMEOUT_S = 1.0

FeedbackCallback = Callable[[Feedback, float], None]  # (feedback, arrival_time_s)
NoticeCallback = Callable[[Notice], None]
GainsCallback = Callable[[FeedbackGains], None]


@dataclass
class LinkStats:
    """Counters of one link over the process lifetime."""

    connects: int = 0
    connect_failures: int = 0
    refusals: int = 0  # fatal refusals (hello/auth)
    percepts_sent: int = 0
    percepts_dropped_full: int = 0  # buffer overflow: the oldest percept was dropped
    percepts_dropped_stale: int = 0  # older than buffer_max_age_s when its turn came
    statuses_sent: int = 0
    feedback_received: int = 0
    notices_received: int = 0
    gains_received: int = 0
    errors_received: int = 0
    errors_by_code: dict[str, int] = field(default_factory=dict)
    undecodable_received: int = 0
    clouds_sent: int = 0  # whole clouds (all their messages) put on the socket
    clouds_dropped: int = 0  # disconnected, backlogged, replaced by a newer one, or stale
    cloud_bytes_up: int = 0
    bytes_up: int = 0
    bytes_down: int = 0
    send_latency_s: float = 0.0  # moving average of capture → put on the socket

    @property
    def percepts_dropped(self) -> int:
        return self.percepts_dropped_full + self.percepts_dropped_stale


class HandshakeRefusedError(Exception):
    """The server answered the hello with an Error (or closed); `fatal` when retrying cannot help."""

    def __init__(self, detail: str, fatal: bool) -> None:
        super().__init__(detail)
        self.fatal = fatal


class SensorLink:
    """A sensor's reconnecting socket. Call `send_percepts`/`send_status` from the loop's thread."""

    def __init__(
        self,
        settings: Settings,
        hello: Hello,
        on_feedback: FeedbackCallback | None = None,
        on_notice: NoticeCallback | None = None,
        clock: Callable[[], float] = time.time,
        rng: random.Random | None = None,
        on_gains: GainsCallback | None = None,
    ) -> None:
        self._settings = settings
        self._hello = hello.model_copy(update={"encoding": settings.encoding})
        self._on_feedback = on_feedback
        self._on_notice = on_notice
        self._on_gains = on_gains
        self._clock = clock
        self._rng = rng or random.Random()
        self._outbox: deque[Percepts] = deque()
        self._status: SensorStatus | None = None
        self._cloud: deque[SemanticCloud] = deque()  # the messages of at most one cloud
        self._wake = asyncio.Event()
        self._stop = asyncio.Event()
        self._bye_reason = ""
        self._attempt = 0
        self._encoding: Encoding | None = None
        self._in_flight = False  # a percept is off the buffer but not yet on the socket
        # Capture times of percepts that waited in the buffer (an outage): their feedback does not
        # measure the live loop's delay.
        self._backlog_captures: deque[float] = deque(maxlen=settings.buffer_max_percepts)
        self.stats = LinkStats()

    @property
    def connected(self) -> bool:
        return self._encoding is not None

    @property
    def encoding(self) -> Encoding | None:
        """The negotiated encoding while connected, else None."""
        return self._encoding

    @property
    def buffered(self) -> int:
        return len(self._outbox)

    def send_percepts(self, percepts: Percepts) -> None:
        """Queue percepts for sending; never blocks. A full buffer drops its oldest entry."""
        if len(self._outbox) >= self._settings.buffer_max_percepts:
            self._outbox.popleft()
            self.stats.percepts_dropped_full += 1
        self._outbox.append(percepts)
        self._wake.set()

    def send_cloud(self, messages: list[SemanticCloud]) -> bool:
        """Queue one cloud (its messages) behind percepts; never blocks. Dropped (False) when the
        link is down or percepts are waiting; replaces an unsent older cloud."""
        if not self.connected or self._outbox or not messages:
            self.stats.clouds_dropped += 1
            return False
        if self._cloud:
            self.stats.clouds_dropped += 1
        self._cloud = deque(messages)
        self._wake.set()
        return True

    @property
    def cloud_pending(self) -> bool:
        return bool(self._cloud)

    def send_status(self, status: SensorStatus) -> None:
        """Send a status when connected; only the latest unsent status is kept."""
        self._status = status
        self._wake.set()

    def stop(self, reason: str = "shutdown") -> None:
        """Ask `run()` to say Bye and return."""
        self._bye_reason = reason
        self._stop.set()

    def was_backlogged(self, capture_time_s: float) -> bool:
        """True when the percepts captured at `capture_time_s` were sent late, from the buffer."""
        return capture_time_s in self._backlog_captures

    async def drain(self, timeout_s: float) -> bool:
        """Wait (at most `timeout_s`) until the buffer is flushed; True when it is empty."""
        deadline = time.monotonic() + timeout_s
        while (self._outbox or self._in_flight) and self.connected and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        return not self._outbox

    async def run(self) -> None:
        """Connect, serve, reconnect with backoff — until `stop()`."""
        url = self._settings.stream_url()
        while not self._stop.is_set():
            fatal = False
            connects_before = self.stats.connects
            try:
                await self._session(url)
            except HandshakeRefusedError as e:
                fatal = e.fatal
                self.stats.refusals += int(fatal)
                log.error("%s refused the sensor %r: %s%s", url, self._settings.sensor_id, e,
                          " (will not help to retry soon; check the token, sensor id and version)"
                          if fatal else "")
            except InvalidStatus as e:
                code = e.response.status_code
                fatal = code in FATAL_HTTP_STATUSES
                self.stats.refusals += int(fatal)
                log.error("%s refused the upgrade: HTTP %d%s", url, code,
                          " (check the token and sensor id)" if fatal else "")
            except (OSError, TimeoutError, ConnectionClosed, InvalidHandshake, DecodeError,
                    ValidationError) as e:
                if self.stats.connects > connects_before:
                    log.warning("lost the backend %s (%s); running autonomously, reconnecting", url, e)
                else:
                    self.stats.connect_failures += 1
                    log.log(logging.WARNING if self._attempt == 0 else logging.DEBUG,
                            "backend %s unreachable (%s: %s); running autonomously, retrying",
                            url, type(e).__name__, e)
            if self._stop.is_set():
                break
            delay_s = self._next_delay_s(fatal)
            try:
                await asyncio.wait_for(self._stop.wait(), delay_s)
            except TimeoutError:
                pass

    def _next_delay_s(self, fatal: bool) -> float:
        s = self._settings
        if fatal:
            self._attempt = max(self._attempt, 64)
        base_s = min(s.backoff_max_s, s.backoff_initial_s * 2.0 ** min(self._attempt, 64))
        self._attempt += 1
        # "Equal jitter": at least half the base, so N sensors restarting together spread out.
        return base_s * (0.5 + 0.5 * self._rng.random())

    async def _session(self, url: str) -> None:
        s = self._settings
        async with connect(
            url,
            additional_headers={"Authorization": f"Bearer {s.token}"},
            open_timeout=s.open_timeout_s,
            close_timeout=_BYE_TIMEOUT_S,
            compression=None,  # messages are small and already compact; deflate only adds latency
            max_size=_MAX_FRAME_BYTES,
            proxy=None,  # sensors talk to their backend directly
        ) as ws:
            encoding = await self._handshake(ws)
            self._attempt = 0
            self.stats.connects += 1
            self._encoding = encoding
            log.info("connected to %s as %r (%s); %d percepts buffered", url, s.sensor_id,
                     encoding.value, len(self._outbox))
            try:
                await self._serve(ws, encoding)
            finally:
                self._encoding = None
                if self._cloud:  # a cloud never waits out an outage
                    self._cloud.clear()
                    self.stats.clouds_dropped += 1

    async def _handshake(self, ws: ClientConnection) -> Encoding:
        await self._send_message(ws, self._hello, Encoding.json)
        try:
            raw = await asyncio.wait_for(ws.recv(), self._settings.hello_timeout_s)
        except TimeoutError:
            timeout_s = self._settings.hello_timeout_s
            raise HandshakeRefusedError(f"no hello_ack within {timeout_s} s", False) from None
        except ConnectionClosed as e:
            raise HandshakeRefusedError(f"socket closed during hello ({e})", False) from None
        self._count_down(raw)
        msg = decode(raw)
        if isinstance(msg, HelloAck):
            if msg.encoding != self._hello.encoding:
                log.info("server chose encoding %s (asked for %s)", msg.encoding.value,
                         self._hello.encoding.value)
            return msg.encoding
        if isinstance(msg, Error):
            self._count_error(msg)
            where = f" (field {msg.field})" if msg.field else ""
            fatal = msg.code in FATAL_ERROR_CODES
            raise HandshakeRefusedError(f"{msg.code.value}: {msg.detail}{where}", fatal)
        raise HandshakeRefusedError(f"expected hello_ack, got {msg.type}", False)

    async def _serve(self, ws: ClientConnection, encoding: Encoding) -> None:
        tasks = {
            asyncio.create_task(self._receive(ws), name="link-receive"),
            asyncio.create_task(self._send_loop(ws, encoding), name="link-send"),
            asyncio.create_task(self._stop.wait(), name="link-stop"),
        }
        try:
            done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
        if self._stop.is_set():
            try:
                await asyncio.wait_for(self._send_message(ws, Bye(reason=self._bye_reason[:256]), encoding),
                                       _BYE_TIMEOUT_S)
            except (ConnectionClosed, TimeoutError):
                pass
            return
        for t in done:
            if not t.cancelled() and t.exception() is not None:
                raise t.exception()  # type: ignore[misc]
        log.warning("backend closed the socket (%s); running autonomously, reconnecting",
                    ws.close_reason or ws.close_code)

    async def _send_loop(self, ws: ClientConnection, encoding: Encoding) -> None:
        max_age_s = self._settings.buffer_max_age_s
        alpha = self._settings.feedback_delay_smoothing
        while True:
            while self._status is not None or self._outbox or self._cloud:
                if not self._outbox and self._status is None:
                    await self._send_cloud_part(ws, encoding)
                    continue
                if self._status is not None:
                    status, self._status = self._status, None
                    await self._send_message(ws, status, encoding)
                    self.stats.statuses_sent += 1
                    continue
                percepts = self._outbox.popleft()
                now_s = self._clock()
                if now_s - percepts.capture_time_s > max_age_s:
                    self.stats.percepts_dropped_stale += 1
                    continue
                stamped = percepts.model_copy(update={"sent_time_s": now_s})
                self._in_flight = True
                try:
                    await self._send_message(ws, stamped, encoding)
                except BaseException:
                    self._requeue(percepts)
                    raise
                finally:
                    self._in_flight = False
                self.stats.percepts_sent += 1
                latency_s = max(0.0, now_s - percepts.capture_time_s)
                if latency_s > self._settings.feedback_max_age_s:
                    self._backlog_captures.append(percepts.capture_time_s)
                self.stats.send_latency_s += alpha * (latency_s - self.stats.send_latency_s)
                if self._outbox:  # flushing a backlog: let frames and feedback through between sends
                    await asyncio.sleep(0)
            self._wake.clear()
            await self._wake.wait()

    async def _send_cloud_part(self, ws: ClientConnection, encoding: Encoding) -> None:
        """One message of the pending cloud (percepts get the socket back between messages)."""
        msg = self._cloud.popleft()
        if self._clock() - msg.capture_time_s > self._settings.buffer_max_age_s:
            self._cloud.clear()
            self.stats.clouds_dropped += 1
            return
        before = self.stats.bytes_up
        await self._send_message(ws, msg, encoding)
        self.stats.cloud_bytes_up += self.stats.bytes_up - before
        if not self._cloud:
            self.stats.clouds_sent += 1
        await asyncio.sleep(0)

    def _requeue(self, percepts: Percepts) -> None:
        if len(self._outbox) < self._settings.buffer_max_percepts:
            self._outbox.appendleft(percepts)
        else:  # the buffer filled up meanwhile: the newer percepts are worth more
            self.stats.percepts_dropped_full += 1

    async def _receive(self, ws: ClientConnection) -> None:
        async for raw in ws:
            arrival_time_s = self._clock()
            self._count_down(raw)
            try:
                msg = decode(raw)
            except (DecodeError, ValidationError) as e:
                self.stats.undecodable_received += 1
                log.warning("undecodable message from the backend: %s", str(e).splitlines()[0])
                continue
            self._dispatch(msg, arrival_time_s)

    def _dispatch(self, msg: _Msg, arrival_time_s: float) -> None:
        if isinstance(msg, Feedback):
            self.stats.feedback_received += 1
            if self._on_feedback is not None:
                self._on_feedback(msg, arrival_time_s)
        elif isinstance(msg, Error):
            self._count_error(msg)
            log.warning("backend refused a %s: %s: %s%s", msg.message_type or "message", msg.code.value,
                        msg.detail, f" (field {msg.field})" if msg.field else "")
        elif isinstance(msg, Notice):
            self.stats.notices_received += 1
            log.log(logging.WARNING if msg.level == "warning" else logging.INFO, "backend: %s", msg.text)
            if self._on_notice is not None:
                self._on_notice(msg)
        elif isinstance(msg, FeedbackGains):
            self.stats.gains_received += 1
            if self._on_gains is not None:
                self._on_gains(msg)
        elif isinstance(msg, Bye):
            log.info("backend said bye: %s", msg.reason or "(no reason)")
        else:
            log.warning("unexpected %s from the backend after the handshake", msg.type)

    def _count_error(self, msg: Error) -> None:
        self.stats.errors_received += 1
        self.stats.errors_by_code[msg.code.value] = self.stats.errors_by_code.get(msg.code.value, 0) + 1

    def _count_down(self, raw: str | bytes) -> None:
        self.stats.bytes_down += len(raw.encode("utf-8") if isinstance(raw, str) else raw)

    async def _send_message(self, ws: ClientConnection, msg: _Msg, encoding: Encoding) -> None:
        payload = encode(msg, encoding)
        if isinstance(payload, str):
            data = payload.encode("utf-8")
            await ws.send(data, text=True)
        else:
            data = payload
            await ws.send(data)
        self.stats.bytes_up += len(data)
