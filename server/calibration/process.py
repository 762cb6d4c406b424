"""The child process that owns a live calibration run's engine.

GTSAM's Python bindings hold the GIL for a whole solve (a cycle: 0.4-0.7 s every 0.5 s; the
end-of-run bundle adjustment: 10-230 s), so on a thread of the server they would starve its event
loop and the fusion thread. The child is started with the "spawn" context (the server has threads:
never fork) and talks over one duplex pipe:

    parent -> child   ("frameset", Frameset)   at most one outstanding (the parent's inbox drops
                      ("stop",)                 the oldest meanwhile); "stop": finish() and exit
    child -> parent   ("ready", RunSnapshot)    once, before the first frameset is read
                      ("snapshot", RunSnapshot) after each frameset (also the parent's credit)
                      ("final", RunSnapshot)    the run ended (stopped, converged, finished, failed)

The child exits on "final" or when the parent's end of the pipe closes.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import signal
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from api.camera import CameraModel
from api.rest import CalibrationRunState
from server.calibration.config import CalibrationSettings
from server.logs import kv

log = logging.getLogger(__name__)

# The server runs threads (event loop, fusion): a forked child could inherit a held lock.
CONTEXT: Final = mp.get_context("spawn")


@dataclass(frozen=True)
class RunSnapshot:
    """Everything the server reads of a run: its REST state and the poses to apply."""

    state: CalibrationRunState
    poses_world_camera: dict[str, NDArray[np.float64]]  # T_world_camera by camera id
    unconstrained: dict[str, str]  # camera id -> reason
    pid: int  # of the process that owns the engine


def child_main(
    conn: Connection, run_id: int, cameras: Mapping[str, CameraModel], T_initial: Mapping[str, NDArray[np.float64]],
    settings: CalibrationSettings | None, reference_camera: str | None, engine_factory: Callable[..., Any],
) -> None:
    """Entry point of the child: an in-process CalibrationRun driven by the parent's messages."""
    from server.calibration.run import CalibrationRun

    # The parent owns this process's lifetime (pipe, terminate, close): a Ctrl-C on the server's
    # terminal reaches its whole process group, and must not end the run as a "failure" here.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    run = CalibrationRun(run_id, cameras, T_initial, settings, reference_camera, engine_factory=engine_factory)
    try:
        conn.send(("ready", run.snapshot()))
        while True:
            try:
                message = conn.recv()
            except EOFError:  # the parent is gone
                return
            if message[0] == "frameset":
                _guarded(run, run.process, message[1])
                if run.status != "running":  # converged, duration reached, or failed
                    conn.send(("final", run.snapshot()))
                    return
                conn.send(("snapshot", run.snapshot()))
            elif message[0] == "stop":
                _guarded(run, run.stop)
                conn.send(("final", run.snapshot()))
                return
    except (BrokenPipeError, ConnectionResetError):  # the parent is gone
        return
    finally:
        conn.close()


def _guarded(run: Any, step: Callable[..., object], *args: object) -> None:
    try:
        step(*args)
    except Exception as exc:  # reported to the parent as status "failed"
        log.exception(kv("calibration_run_failed", run=run.run_id, pid=os.getpid()))
        run.status, run.error = "failed", f"{type(exc).__name__}: {exc}"
