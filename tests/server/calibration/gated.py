"""A CalibrationEngine whose add_frameset waits for the test (importable by a spawned child)."""

from __future__ import annotations

import multiprocessing
import signal
import threading
from typing import Any

from server.calibration.engine import CalibrationEngine, CycleStats
from server.fusion.types import Frameset


class GatedEngine(CalibrationEngine):
    """Sets `busy`, then holds add_frameset until `release` is set (a solve the test controls)."""

    def __init__(self, *args: Any, busy: Any, release: Any) -> None:
        super().__init__(*args)
        self.busy, self.release = busy, release

    def add_frameset(self, frameset: Frameset) -> CycleStats | None:
        self.busy.set()
        if not self.release.wait(120.0):  # never hang a test run for good
            raise TimeoutError("the test never released the gated engine")
        return super().add_frameset(frameset)


class FailingBundleEngine(CalibrationEngine):
    """An engine whose final bundle adjustment raises (a GTSAM error at the end of a good run)."""

    def finish(self) -> None:
        raise RuntimeError("indeterminant linear system")


class HangingBundleEngine(CalibrationEngine):
    """An engine whose final bundle adjustment never ends (a solve far slower than the stop timeout)."""

    def finish(self) -> None:
        threading.Event().wait(120.0)  # past the test's limits; an orphaned child does not linger


class StubbornHangingBundleEngine(HangingBundleEngine):
    """A hanging final bundle adjustment in a child that ignores SIGTERM from its start (only SIGKILL ends
    it); the copy the run builds in the test's own process leaves its signals alone."""

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        if multiprocessing.parent_process() is not None:
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
