"""The demo, running for the whole e2e module: backend, 3D view and simulated sensor processes.

Browser tests drive /usr/bin/chromium through playwright-core (tests/e2e/node_modules, installed
by scripts/test.sh); without them the browser tests skip and say what is missing.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from smartedge.orchestrate import free_port

E2E_DIR = Path(__file__).resolve().parent
ARTIFACTS = E2E_DIR.parents[1] / "artifacts"
CHROMIUM = Path("/usr/bin/chromium")
DRIVER = E2E_DIR / "browser.mjs"
SENSORS = ("cam_0", "cam_1", "cam_2", "cam_3")
DEMO_START_TIMEOUT_S = 90.0


@dataclass(frozen=True)
class Demo:
    console_url: str
    viewer_url: str
    admin_token: str
    data_dir: Path

    def get(self, path: str) -> httpx.Response:
        return httpx.get(self.console_url.rstrip("/") + path, timeout=10.0,
                         headers={"Authorization": f"Bearer {self.admin_token}"})


def browser_missing() -> str | None:
    if not CHROMIUM.exists():
        return f"{CHROMIUM} missing (apt-get install -y chromium; scripts/test.sh does it)"
    if shutil.which("node") is None:
        return "node missing (apt-get install -y nodejs npm; scripts/test.sh does it)"
    if not (E2E_DIR / "node_modules" / "playwright-core").exists():
        return "playwright-core missing (cd tests/e2e && npm ci; scripts/test.sh does it)"
    return None


def run_browser(scenario: str, args: dict[str, object], timeout_s: float = 150.0) -> dict[str, object]:
    """Run one browser.mjs scenario; returns its JSON result (assert on result['ok'] yourself)."""
    proc = subprocess.run(["node", str(DRIVER), scenario, json.dumps(args)], cwd=E2E_DIR,
                          capture_output=True, text=True, timeout=timeout_s)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    if not lines:
        return {"ok": False, "error": f"no result (exit {proc.returncode}): {proc.stderr[-2000:]}"}
    return json.loads(lines[-1])


@pytest.fixture(scope="session")
def artifacts() -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    return ARTIFACTS


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Demo]:
    reason = browser_missing()
    if reason:
        pytest.skip(reason)
    data_dir = tmp_path_factory.mktemp("demo")
    port, viewer_port = free_port(), free_port()
    cmd = [sys.executable, "-m", "smartedge.cli", "demo", "--port", str(port),
           "--viewer-port", str(viewer_port), "--data-dir", str(data_dir), "--sensors", str(len(SENSORS)),
           "--persons", "2", "--rate", "10", "--duration", "900"]
    log_path = data_dir / "demo.out"
    with open(log_path, "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        urls = _wait_for_urls(proc, log_path)
        tokens = json.loads((data_dir / "demo-tokens.json").read_text())
        demo = Demo(urls["console"], urls["3d view"], tokens["admin_token"], data_dir)
        _wait_streaming(demo)
        yield demo
    finally:
        # SIGTERM: under a non-interactive shell's background job (a CI runner) SIGINT arrives ignored.
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _wait_for_urls(proc: subprocess.Popen[bytes], log_path: Path) -> dict[str, str]:
    deadline = time.monotonic() + DEMO_START_TIMEOUT_S
    while time.monotonic() < deadline:
        text = log_path.read_text()
        urls = {k: line.split(": ", 1)[1].strip() for line in text.splitlines()
                for k in ("console", "3d view") if line.startswith(f"{k}: ")}
        if len(urls) == 2:
            return urls
        if proc.poll() is not None:
            raise RuntimeError(f"demo exited with {proc.returncode}:\n{text}")
        time.sleep(0.2)
    raise TimeoutError(f"demo printed no URLs in {DEMO_START_TIMEOUT_S:.0f} s:\n{log_path.read_text()}")


def _wait_streaming(demo: Demo) -> None:
    """Until every sensor streams and the scene has persons (the simulator needs a few seconds)."""
    deadline = time.monotonic() + DEMO_START_TIMEOUT_S
    while time.monotonic() < deadline:
        sensors = demo.get("/api/v1/sensors").json()
        scene = demo.get("/api/v1/scene").json()
        if {s["sensor_id"] for s in sensors if s["percepts_per_s"] > 0} >= set(SENSORS) and scene["persons"]:
            return
        time.sleep(0.5)
    raise TimeoutError("demo sensors did not all stream")
