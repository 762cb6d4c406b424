"""The console in a real browser with the demo running: login, the live sensors table, a calibration run."""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import SENSORS, Demo, run_browser

pytestmark = pytest.mark.e2e


def test_sensors_table_lists_every_sensor_live(demo: Demo, artifacts: Path) -> None:
    shot = artifacts / "console-sensors.png"
    result = run_browser("console-sensors", {"url": demo.console_url, "token": demo.admin_token,
                                             "sensors": list(SENSORS), "shot": str(shot)})
    assert result["ok"], result.get("error")
    # A wrong token is refused and nothing but the login shows, before and after.
    assert result["wrong"] == {"error": "token rejected", "sensorsVisible": False}
    assert result["before"] == {"loginVisible": True, "sensorsVisible": False, "rowsBefore": 0}
    rows = {r["id"]: r["cells"] for r in result["rows"]}
    assert set(rows) == set(SENSORS)
    for cells in rows.values():
        received_fps = float(cells[3].split(" / ")[0])
        assert cells[2] == "yes" and 5.0 <= received_fps <= 15.0  # the demo streams at 10 Hz
    assert result["viewerHref"] == demo.viewer_url
    assert result["pageErrors"] == []
    assert shot.stat().st_size > 0


def test_calibration_run_from_the_page_shows_progress(demo: Demo, artifacts: Path) -> None:
    probe = demo.get("/api/v1/calibration/runs")
    if probe.status_code in (404, 405):
        pytest.skip(f"GET /api/v1/calibration/runs answers {probe.status_code}: "
                    "calibration runs are not merged yet")
    shot = artifacts / "console-calibration.png"
    result = run_browser("console-calibration", {"url": demo.console_url, "token": demo.admin_token,
                                                 "shot": str(shot)})
    assert result["ok"], result.get("error")
    assert int(result["later"]["cycles"]) > int(result["first"]["cycles"])
    assert result["pageErrors"] == []
