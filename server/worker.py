"""Runs the pipeline on a dedicated thread fed by a bounded queue, so sockets stay responsive."""

from __future__ import annotations

import gc
import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from api.camera import CameraModel
from api.rest import SceneState
from server.fusion.types import Frameset, FusionOutput, Pipeline
from server.logs import kv

log = logging.getLogger(__name__)


def with_frameset_facts(scene: SceneState, frameset: Frameset) -> SceneState:
    """Stamp the scene with what only the frameset knows: its sensors and replayed frame number."""
    frames = [v.percepts.source_frame for v in frameset.views.values() if v.percepts.source_frame >= 0]
    source_frame = Counter(frames).most_common(1)[0][0] if frames else None
    return scene.model_copy(update={"sensors_in_frameset": sorted(frameset.views),
                                    "source_frame": source_frame})


@dataclass(frozen=True)
class Job:
    frameset: Frameset
    cameras: Mapping[str, CameraModel]
    pipeline_delay_s: Mapping[str, float]


class PipelineWorker:
    """`submit` from the event loop; `on_output` is called on the worker thread with each result
    (the hub hands it back to the loop with `call_soon_threadsafe`)."""

    def __init__(self, pipeline: Pipeline, on_output: Callable[[FusionOutput], None], maxlen: int) -> None:
        self._pipeline = pipeline
        self._on_output = on_output
        self._jobs: queue.Queue[Job | None] = queue.Queue(maxsize=maxlen)
        self._thread = threading.Thread(target=self._run, name="pipeline", daemon=True)
        self.dropped_total = 0
        self.failed_total = 0
        self.processed_total = 0

    def start(self) -> None:
        # Everything alive now (modules, app, models) lives as long as the process: moved out of the
        # collector's generations, a full collection scans only what the stream allocates. Measured
        # in the live Shelf bench: full collections of the start-up heap stalled the server 100-200
        # ms (twice per 12 s replay), each a frameset lost or late at every sensor.
        gc.collect()
        gc.freeze()
        self._thread.start()

    def submit(self, job: Job) -> None:
        """Queue a frameset; when the pipeline falls behind the oldest waiting one is dropped."""
        while True:
            try:
                self._jobs.put_nowait(job)
                return
            except queue.Full:
                try:
                    self._jobs.get_nowait()
                    self.dropped_total += 1
                except queue.Empty:
                    pass

    def stop(self, timeout_s: float = 5.0) -> None:
        if not self._thread.is_alive():
            return
        while True:  # make room for the sentinel even if the queue is full
            try:
                self._jobs.put_nowait(None)
                break
            except queue.Full:
                try:
                    self._jobs.get_nowait()
                except queue.Empty:
                    pass
        self._thread.join(timeout_s)

    def _run(self) -> None:
        while (job := self._jobs.get()) is not None:
            t0 = time.perf_counter()
            try:
                output = self._pipeline.process(job.frameset, job.cameras, job.pipeline_delay_s, time.time())
            except Exception:
                # A pipeline bug must not stop the loop for every later frameset.
                self.failed_total += 1
                log.exception(kv("pipeline_failed", frameset_id=job.frameset.frameset_id))
                continue
            if not output.fusion_ms:
                output.fusion_ms = (time.perf_counter() - t0) * 1e3
            output.scene = with_frameset_facts(output.scene, job.frameset)
            self.processed_total += 1
            self._on_output(output)
