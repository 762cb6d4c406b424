"""The sensor process: source → perception → link, and feedback back into perception.

Threads and the loop:
- the source's `frames()` blocks (it is paced in real time), so it runs in a capture thread, which
  also perceives each frame and builds (and records) its Percepts, then hands them to the event
  loop: one thread hop per frame instead of three (capture → loop → perception executor → loop).
  On `bench loop` (16 × 30 Hz) that was no measurable CPU change (2.6-2.7 ms per frame either
  way; the frame's compute dominates), but one wake-up less per frame. When a frame is due while
  the previous one is still being perceived, only the newest frame that is due is perceived; the
  ones it supersedes are counted as dropped, so latency never builds up — except that after a
  short stall, when perception has room, the late frames are caught up (edge_client.pacing);
- the link (socket, reconnects, buffering), feedback handling and the 1 Hz status run on the loop;
- a source with a depth capability (`source.clouds`, edge_client.perception.cloud.CloudMaker)
  gets a second one-thread executor for its semantic clouds (about 1 Hz): a frame starts a cloud
  only when the last one is done, the link is up and no percept waits, so clouds never hold up
  perception or percepts — they are skipped instead.

Local autonomy: nothing here waits for the backend. While it is away the sensor keeps perceiving
(without feedback), the link buffers boundedly and resumes by itself.
"""

from __future__ import annotations

import asyncio
import gc
import json
import logging
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import IO, Any

from api.camera import Extrinsics, Intrinsics
from api.messages import Capability, Feedback, FeedbackGains, Hello, Percepts, SensorStatus
from edge_client.link import SensorLink
from edge_client.pacing import drop_late_frame
from edge_client.perception.cloud import CloudMaker
from edge_client.perception.feedback_fusion import FeedbackSettings
from edge_client.recording import PerceptRecorder, RecordingHeader
from edge_client.settings import Settings
from edge_client.sources.base import Perception, Source, SourceFrame

log = logging.getLogger(__name__)

PERCEIVE_TIMES_KEPT = 15  # the median of this many perception times tells whether it has room
_MAX_REPORTED_DELAY_S = 60.0  # Percepts.feedback_delay_s is bounded by the contract


class MovingAverage:
    """Exponential moving average: value ← value + w·(sample − value), starting at `initial`."""

    def __init__(self, initial: float, weight: float) -> None:
        self.value = initial
        self.weight = weight
        self.samples = 0

    def update(self, sample: float) -> float:
        self.value += self.weight * (sample - self.value)
        self.samples += 1
        return self.value


def apply_feedback_gains(perception: object, gains: FeedbackGains) -> bool:
    """Give `perception` the backend's feedback gains: its `settings.feedback` (a FeedbackSettings,
    as in the top-down, bottom-up and image perceptions) is replaced in one attribute swap, which the
    perception thread picks up on its next frame. False when the perception has no such settings
    (a replay of recorded percepts) or rejects the gains (ValueError, logged)."""
    settings = getattr(perception, "settings", None)
    current = getattr(settings, "feedback", None)
    if not isinstance(current, FeedbackSettings):
        log.info("feedback gains α %.3g β %.3g ignored: this perception has no feedback settings",
                 gains.alpha, gains.beta)
        return False
    try:
        feedback = replace(current, alpha=gains.alpha, beta=gains.beta, enabled=gains.enabled)
        new_settings = replace(settings, feedback=feedback)  # type: ignore[type-var]
    except (TypeError, ValueError) as e:
        log.warning("feedback gains from the backend refused: %s", e)
        return False
    perception.settings = new_settings  # type: ignore[attr-defined]
    log.info("feedback gains now α %.3g β %.3g (feedback %s)", gains.alpha, gains.beta,
             "on" if gains.enabled else "off")
    return True


class FeedbackLog:
    """JSON lines, one per received feedback, with its arrival time at the sensor (benchmarks)."""

    def __init__(self, path: str | Path) -> None:
        self._file: IO[str] = Path(path).open("w", encoding="utf-8")

    def write(self, feedback: Feedback, arrival_time_s: float) -> None:
        self._file.write(json.dumps({
            "arrival_time_s": arrival_time_s,
            "source_capture_time_s": feedback.source_capture_time_s,
            "capture_time_s": feedback.capture_time_s,
            "server_time_s": feedback.server_time_s,
            "frameset_id": feedback.frameset_id,
            "persons": len(feedback.persons),
            "round_trip_ms": (arrival_time_s - feedback.source_capture_time_s) * 1e3,
        }) + "\n")

    def close(self) -> None:
        self._file.close()


@dataclass
class SensorSummary:
    """What one run did; printed as the last line (JSON) of `smartedge sensor`."""

    sensor_id: str
    frames_captured: int = 0
    frames_perceived: int = 0
    frames_dropped: int = 0  # perception was busy: a newer frame replaced this one
    frames_caught_up: int = 0  # perceived although late (after a stall; edge_client.pacing)
    perception_errors: int = 0
    percepts_recorded: int = 0
    clouds_made: int = 0
    clouds_skipped: int = 0  # due but the previous cloud was still being made, or the link busy/down
    cloud_errors: int = 0
    feedback_delay_s: float = 0.0
    # Process CPU over run() (all threads: capture, perception, loop), and per perceived frame: the
    # figure that decides how many sensors share a core (wall latency on a loaded machine is noise).
    cpu_s: float = 0.0
    cpu_ms_per_frame: float | None = None
    capture_cpu_s: float = 0.0  # of which the capture thread (source, perception, recording)
    link: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps(asdict(self))


class Sensor:
    """One edge sensor. `await run()` until the source ends, a limit is hit or `request_stop()`."""

    def __init__(
        self,
        settings: Settings,
        source: Source,
        perception: Perception,
        *,
        camera: tuple[Intrinsics, Extrinsics | None] | None = None,
        record_path: str | Path | None = None,
        feedback_log_path: str | Path | None = None,
        duration_s: float | None = None,
        max_frames: int | None = None,
        clock: Callable[[], float] = time.time,
        clouds: CloudMaker | None = None,
    ) -> None:
        """`clouds`: the depth capability (default: the source's `clouds` attribute, if any)."""
        self.settings = settings
        self.source = source
        self.perception = perception
        self.clouds: CloudMaker | None = clouds if clouds is not None else getattr(source, "clouds", None)
        intrinsics, extrinsics = (source.intrinsics, source.extrinsics_guess) if camera is None else camera
        capabilities = [Capability.keypoints] + ([Capability.semantic_cloud] if self.clouds else [])
        self.hello = Hello(
            sensor_id=settings.sensor_id, kind=settings.kind, intrinsics=intrinsics,
            extrinsics_guess=extrinsics, capabilities=capabilities, encoding=settings.encoding,
            nominal_rate_hz=min(1000.0, max(1e-3, source.nominal_rate_hz)),
        )
        self.link = SensorLink(settings, self.hello, on_feedback=self._on_feedback, clock=clock,
                               on_gains=self._on_feedback_gains)
        self.duration_s = duration_s
        self.max_frames = max_frames
        self._clock = clock
        self._record_path = record_path
        self._feedback_log_path = feedback_log_path
        self._recorder: PerceptRecorder | None = None
        self._feedback_log: FeedbackLog | None = None
        self.feedback_delay = MovingAverage(settings.feedback_delay_initial_s,
                                            settings.feedback_delay_smoothing)
        self.latest_feedback: Feedback | None = None
        self.summary = SensorSummary(sensor_id=settings.sensor_id)
        self._stop = asyncio.Event()
        self._stop_reason = ""
        self._capture_stop = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._cloud_executor: ThreadPoolExecutor | None = None
        self._cloud_busy = False
        self._last_cloud_capture_s = -float("inf")

    def request_stop(self, reason: str = "shutdown") -> None:
        """Stop soon (safe to call from a signal handler on the loop)."""
        if not self._stop.is_set():
            self._stop_reason = reason
            log.info("stopping: %s", reason)
        self._capture_stop.set()
        self._stop.set()

    async def run(self) -> SensorSummary:
        self._loop = asyncio.get_running_loop()
        cpu_start_s = time.process_time()
        if self._record_path is not None:
            header = RecordingHeader(self.settings.sensor_id, self.hello.intrinsics,
                                     self.hello.extrinsics_guess)
            self._recorder = PerceptRecorder(self._record_path, header)
        if self._feedback_log_path is not None:
            self._feedback_log = FeedbackLog(self._feedback_log_path)
        if self.clouds is not None:
            self._cloud_executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cloud")
        capture = threading.Thread(target=self._capture, name="capture", daemon=True)
        link_task = asyncio.create_task(self.link.run(), name="link")
        status_task = asyncio.create_task(self._status_loop(), name="status")
        # The start-up heap (modules, models, a replay's frames) lives as long as the process; out
        # of the collector's generations, full collections stop scanning it. Measured on the live
        # Shelf bench: 120-340 ms full collections, in phase across the sensor processes.
        gc.collect()
        gc.freeze()
        capture.start()
        try:
            try:
                await asyncio.wait_for(self._stop.wait(), self.duration_s)
            except TimeoutError:
                self.request_stop(f"duration {self.duration_s} s reached")
        finally:
            self.request_stop(self._stop_reason or "shutdown")
            self.source.close()
            status_task.cancel()
            # The capture thread's last percepts (already recorded) reach the link before it drains.
            await asyncio.to_thread(capture.join, 2.0)
            await asyncio.sleep(0)
            if self.link.connected and self.link.buffered:
                await self.link.drain(self.settings.drain_timeout_s)
            self.link.stop(self._stop_reason)
            await asyncio.gather(link_task, status_task, return_exceptions=True)
            if self._cloud_executor is not None:
                self._cloud_executor.shutdown(wait=False, cancel_futures=True)
            if self._recorder is not None:
                self.summary.percepts_recorded = self._recorder.count
                self._recorder.close()
            if self._feedback_log is not None:
                self._feedback_log.close()
        self.summary.feedback_delay_s = self.feedback_delay.value
        self.summary.cpu_s = time.process_time() - cpu_start_s
        if self.summary.frames_perceived:
            self.summary.cpu_ms_per_frame = 1e3 * self.summary.cpu_s / self.summary.frames_perceived
        self.summary.link = asdict(self.link.stats)
        return self.summary

    # --- capture thread -------------------------------------------------------------------

    def _capture(self) -> None:
        """Capture thread: frames → Percepts (perceived and recorded here) → the loop."""
        assert self._loop is not None
        period_s = 1.0 / max(self.source.nominal_rate_hz, 1e-3)
        cpu_start_s = time.thread_time()
        perceive_wall_s: deque[float] = deque(maxlen=PERCEIVE_TIMES_KEPT)  # recent wall s per frame
        try:
            for frame in self.source.frames():
                if self._capture_stop.is_set():
                    break
                self.summary.frames_captured += 1
                # Its successor is due already: newest wins, unless catching up is cheap (pacing).
                lag_s = self._clock() - frame.capture_time_s
                if lag_s >= period_s:  # only then does perception's recent time matter
                    perceive_s = statistics.median(perceive_wall_s) if perceive_wall_s else 0.0
                    if drop_late_frame(lag_s, period_s, perceive_s, self.settings.catch_up_s):
                        self.summary.frames_dropped += 1
                        continue
                    self.summary.frames_caught_up += 1
                if self.clouds is not None:  # else no wake-up of the loop before perceiving
                    self._call_on_loop(self._maybe_start_cloud, frame)
                started_s = time.perf_counter()
                percepts = self._perceive(frame, self.latest_feedback, self.feedback_delay.value)
                perceive_wall_s.append(time.perf_counter() - started_s)
                if percepts is None:
                    continue
                self.summary.frames_perceived += 1
                self._call_on_loop(self._on_percepts, percepts)
                if self.max_frames is not None and self.summary.frames_perceived >= self.max_frames:
                    self._call_on_loop(self.request_stop, f"{self.max_frames} frames perceived")
                    return
        except Exception:
            log.exception("the source failed; stopping")
        finally:
            self.summary.capture_cpu_s = time.thread_time() - cpu_start_s
            self._call_on_loop(self.request_stop, "the source ended")

    def _call_on_loop(self, fn: Callable[..., None], *args: Any) -> None:
        assert self._loop is not None
        try:
            self._loop.call_soon_threadsafe(fn, *args)
        except RuntimeError:  # the loop is already closed: the process is exiting
            pass

    # --- on the loop ---------------------------------------------------------------------

    def _on_percepts(self, percepts: Percepts) -> None:
        self.link.send_percepts(percepts)

    def _maybe_start_cloud(self, frame: SourceFrame) -> None:
        if self.clouds is None or self._cloud_executor is None or self._stop.is_set():
            return
        # Half a frame of slack, so a 1 Hz cloud falls on every 30th frame of a 30 Hz source.
        slack_s = 0.5 / max(self.source.nominal_rate_hz, 1e-3)
        if frame.capture_time_s - self._last_cloud_capture_s < 1.0 / self.clouds.rate_hz - slack_s:
            return
        self._last_cloud_capture_s = frame.capture_time_s
        if self._cloud_busy or not self.link.connected or self.link.buffered or self.link.cloud_pending:
            self.summary.clouds_skipped += 1
            return
        self._cloud_busy = True
        assert self._loop is not None
        future = self._loop.run_in_executor(self._cloud_executor, self.clouds.clouds, frame)
        future.add_done_callback(self._on_cloud)

    def _on_cloud(self, future: asyncio.Future[list[Any]]) -> None:
        self._cloud_busy = False
        if future.cancelled():
            return
        if future.exception() is not None:
            self.summary.cloud_errors += 1
            log.error("semantic cloud failed: %s", future.exception())
            return
        self.summary.clouds_made += 1
        self.link.send_cloud(future.result())

    def _on_feedback(self, feedback: Feedback, arrival_time_s: float) -> None:
        delay_s = arrival_time_s - feedback.source_capture_time_s
        # A negative delay means unsynchronised clocks; feedback for percepts that waited out an
        # outage in the buffer measures the outage, not the loop.
        if 0.0 <= delay_s <= _MAX_REPORTED_DELAY_S and not self.link.was_backlogged(
                feedback.source_capture_time_s):
            self.feedback_delay.update(delay_s)
        latest = self.latest_feedback
        if latest is None or feedback.capture_time_s >= latest.capture_time_s:
            self.latest_feedback = feedback
        if self._feedback_log is not None:
            self._feedback_log.write(feedback, arrival_time_s)

    def _on_feedback_gains(self, gains: FeedbackGains) -> None:
        apply_feedback_gains(self.perception, gains)

    def _perceive(
        self, frame: SourceFrame, feedback: Feedback | None, feedback_delay_s: float
    ) -> Percepts | None:
        """Capture thread: one frame → Percepts (recorded here, off the loop)."""
        try:
            persons = self.perception.perceive(frame, feedback)
            percepts = Percepts(
                frame_index=frame.frame_index, capture_time_s=frame.capture_time_s,
                sent_time_s=self._clock(), persons=persons,
                feedback_delay_s=min(_MAX_REPORTED_DELAY_S, max(0.0, feedback_delay_s)),
                source_frame=frame.source_frame,
            )
        except Exception:
            self.summary.perception_errors += 1
            log.exception("perception failed on frame %d; frame skipped", frame.frame_index)
            return None
        if self._recorder is not None:
            self._recorder.write(percepts)
        return percepts

    async def _status_loop(self) -> None:
        period_s = self.settings.status_period_s
        last_t, last_n = time.monotonic(), 0
        while True:
            await asyncio.sleep(period_s)
            now, n = time.monotonic(), self.summary.frames_perceived
            status = SensorStatus(
                fps=(n - last_n) / max(now - last_t, 1e-6),
                latency_ms=self.link.stats.send_latency_s * 1e3,
                # Frames a live source skipped itself (newest wins) count as dropped too.
                dropped_frames=self.summary.frames_dropped + self.link.stats.percepts_dropped
                + int(getattr(self.source, "dropped_frames", 0)),
                buffered=self.link.buffered,
                feedback_delay_s=self.feedback_delay.value,
            )
            last_t, last_n = now, n
            self.link.send_status(status)
            log.debug("status %s", status.model_dump_json())
