"""A process group's children are stopped when its owner is told to stop, however it is told."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from smartedge.orchestrate import STOP_SIGNALS, ProcessGroup

# A liveness bound only (the owner stops its children within about 10 s): no speed is asserted.
TIMEOUT_S = 60.0

OWNER = """
import sys, time
from pathlib import Path
from smartedge.orchestrate import ProcessGroup
with ProcessGroup(Path(sys.argv[1])) as group:
    child = group.start("child", [sys.executable, "-c", "import time; time.sleep(600)"])
    print(child.pid, flush=True)
    time.sleep(600)
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _start_owner(tmp_path: Path, ignore_sigint: bool) -> tuple[subprocess.Popen[str], int]:
    def preexec() -> None:
        # The owner starts with the default actions, whatever this run inherited (`nohup` ignores SIGHUP, a
        # backgrounded shell SIGINT); ignore_sigint: what a non-interactive shell does to `smartedge demo &`.
        for sig in STOP_SIGNALS:
            signal.signal(sig, signal.SIG_DFL)
        if ignore_sigint:
            signal.signal(signal.SIGINT, signal.SIG_IGN)

    # cwd: `-c` then imports this checkout's smartedge, whatever the environment has installed.
    owner = subprocess.Popen([sys.executable, "-c", OWNER, str(tmp_path / "logs")], stdout=subprocess.PIPE,
                             text=True, cwd=Path(__file__).resolve().parents[2],
                             preexec_fn=preexec)
    assert owner.stdout is not None
    child_pid = int(owner.stdout.readline())
    assert _alive(child_pid)
    return owner, child_pid


@pytest.mark.parametrize(("sig", "ignore_sigint"), [
    (signal.SIGTERM, False),
    (signal.SIGINT, False),
    (signal.SIGHUP, False),
    (signal.SIGTERM, True),
], ids=["sigterm", "sigint", "sighup", "sigterm-with-sigint-ignored"])
def test_the_owner_stops_its_children_when_it_is_stopped(tmp_path: Path, sig: signal.Signals,
                                                          ignore_sigint: bool) -> None:
    owner, child_pid = _start_owner(tmp_path, ignore_sigint)
    try:
        owner.send_signal(sig)
        try:
            rc = owner.wait(TIMEOUT_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"the owner ignored {sig.name}")
        assert rc != 0
        deadline = time.monotonic() + TIMEOUT_S
        while _alive(child_pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _alive(child_pid), "the child outlived its group's owner"
    finally:
        owner.kill()
        owner.wait()
        assert owner.stdout is not None
        owner.stdout.close()
        if _alive(child_pid):
            os.kill(child_pid, signal.SIGKILL)


def test_the_group_restores_the_signal_handlers_and_keeps_an_inherited_ignore(tmp_path: Path) -> None:
    before = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    previous_hup = signal.signal(signal.SIGHUP, signal.SIG_IGN)  # as under nohup
    try:
        with ProcessGroup(tmp_path):
            assert signal.getsignal(signal.SIGHUP) == signal.SIG_IGN
            assert signal.getsignal(signal.SIGTERM) is not before[signal.SIGTERM]
        assert signal.getsignal(signal.SIGHUP) == signal.SIG_IGN
    finally:
        signal.signal(signal.SIGHUP, previous_hup)
    assert {s: signal.getsignal(s) for s in STOP_SIGNALS} == before
