"""Start and stop the real processes (backend, sensors) that the demo and the benchmarks run.

Everything runs over loopback; every child is stopped (SIGINT, then SIGKILL) when the group
closes, also on Ctrl-C, SIGTERM, SIGHUP (as a context manager in the main thread) or an exception.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import httpx

API = "/api/v1"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def smartedge_command(*args: str) -> list[str]:
    """The `smartedge` CLI run by this interpreter (works without the console script on PATH).

    Its parser imports only the chosen command's modules, so 16 sensors starting together cost
    0.5 s CPU each, not 1.4 s with every benchmark's numba and onnxruntime (measured).
    """
    return [sys.executable, "-m", "smartedge.cli", *args]


# The signals that stop the process owning a group: Ctrl-C, SIGTERM (kill, docker stop, a service manager)
# and SIGHUP (its terminal closed).
STOP_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class Stopped(KeyboardInterrupt):
    """A stop signal received while a ProcessGroup was open (signum: which)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _interrupt(signum: int, frame: FrameType | None) -> None:
    raise Stopped(signum)


@dataclass
class ProcessGroup:
    """Children started by the demo or a benchmark; closing it stops them all.

    As a context manager in the main thread, the group turns STOP_SIGNALS into Stopped (a
    KeyboardInterrupt) while it is open, so that closing it stops the children: they run in their own
    sessions and would outlive this process, which SIGTERM's and SIGHUP's default actions end without
    unwinding. A signal inherited as ignored stays ignored (`nohup`; SIGINT for a non-interactive shell's
    `smartedge demo &`). Stop signals arriving while the group closes (at most about 10 s) wait until it
    has closed."""

    log_dir: Path
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    _saved_handlers: dict[signal.Signals, Any] = field(default_factory=dict, init=False, repr=False,
                                                       compare=False)

    def start(self, name: str, cmd: Sequence[str],
              env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log = open(self.log_dir / f"{name}.log", "wb")  # noqa: SIM115 - closed with the process
        # One BLAS thread per child (as `smartedge` sets for itself): the maths is tiny matrices.
        full_env = {"OPENBLAS_NUM_THREADS": "1", **os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        try:
            proc = subprocess.Popen(list(cmd), stdout=log, stderr=subprocess.STDOUT, env=full_env,
                                    start_new_session=True)
            self.procs[name] = proc  # before anything can interrupt: close() must know every child
        finally:
            log.close()
        return proc

    def stop(self, name: str, timeout_s: float = 10.0) -> int | None:
        proc = self.procs.pop(name, None)
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        return proc.returncode

    def close(self) -> None:
        for p in self.procs.values():  # signal all first so they shut down in parallel
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        deadline = time.monotonic() + 10.0
        for name in list(self.procs):
            proc = self.procs[name]
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self.procs.clear()

    def failed(self) -> list[str]:
        """Names of children that exited with an error."""
        return [n for n, p in self.procs.items() if p.poll() not in (None, 0)]

    def tail(self, name: str, lines: int = 20) -> str:
        path = self.log_dir / f"{name}.log"
        if not path.exists():
            return ""
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])

    def __enter__(self) -> ProcessGroup:
        if threading.current_thread() is threading.main_thread() and not self._saved_handlers:
            for sig in STOP_SIGNALS:
                if signal.getsignal(sig) != signal.SIG_IGN:
                    self._saved_handlers[sig] = signal.signal(sig, _interrupt)
        return self

    def __exit__(self, *exc: object) -> None:
        deferred: list[int] = []
        for sig in self._saved_handlers:  # a stop signal now waits: it cannot cut the clean-up short
            signal.signal(sig, lambda signum, _frame: deferred.append(signum))
        try:
            self.close()
        finally:
            for sig, handler in self._saved_handlers.items():
                signal.signal(sig, signal.SIG_DFL if handler is None else handler)  # None: set outside Python
            self._saved_handlers.clear()
        if deferred and not isinstance(exc[1], KeyboardInterrupt):
            signal.raise_signal(deferred[0])  # to the restored handler


def wait_healthy(base_url: str, timeout_s: float = 30.0, proc: subprocess.Popen[bytes] | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    last = ""
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"server exited with code {proc.returncode} before it was healthy")
        try:
            r = httpx.get(f"{base_url}{API}/health", timeout=1.0)
            if r.status_code == 200:
                return
            last = f"HTTP {r.status_code}"
        except httpx.HTTPError as e:
            last = str(e)
        time.sleep(0.1)
    raise TimeoutError(f"server at {base_url} not healthy after {timeout_s:.0f} s ({last})")


def start_server(group: ProcessGroup, *, port: int, data_dir: Path, admin_token: str,
                 pipeline: str = "fusion", dashboard_port: int = 0, publish_after: int | None = None,
                 extra_env: dict[str, str] | None = None) -> str:
    """Start `smartedge server` as a child; returns its base URL once healthy."""
    cmd = smartedge_command("server", "--host", "127.0.0.1", "--port", str(port), "--data-dir", str(data_dir),
                            "--pipeline", pipeline, "--dashboard-port", str(dashboard_port))
    if publish_after is not None:
        cmd += ["--publish-after", str(publish_after)]
    proc = group.start("server", cmd, env={"SMARTEDGE_ADMIN_TOKEN": admin_token, **(extra_env or {})})
    base_url = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(base_url, proc=proc)
    except (RuntimeError, TimeoutError) as e:
        raise RuntimeError(f"{e}\n--- server log ---\n{group.tail('server')}") from None
    return base_url


def register_sensor(base_url: str, admin_token: str, sensor_id: str, token: str,
                    kind: str = "static") -> None:
    """Register a sensor with a known token; an existing registration with that id is kept."""
    r = httpx.post(f"{base_url}{API}/sensors", json={"sensor_id": sensor_id, "kind": kind, "token": token},
                   headers={"Authorization": f"Bearer {admin_token}"}, timeout=10.0)
    if r.status_code not in (200, 201, 409):
        raise RuntimeError(f"registering {sensor_id} failed: HTTP {r.status_code} {r.text}")


def ws_url(base_url: str) -> str:
    return base_url.replace("http://", "ws://", 1).replace("https://", "wss://", 1)
