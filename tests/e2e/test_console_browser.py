"""The console in a real browser with the demo running: login, the live sensors table, a calibration
run from start to apply and rollback, and the map page (save a snapshot, download the map)."""

from __future__ import annotations

import re
from pathlib import Path

import httpx
import pytest
from conftest import SENSORS, Demo, run_browser

from api.rest import CalibrationRunCreate

pytestmark = pytest.mark.e2e

PLY_VERTEX_BYTES = 16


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


def store_current_poses(demo: Demo) -> None:
    """The demo's cameras start from the simulator's poses with no stored version; store them (one
    manual version per camera, the last holds all) so there is a version to roll back to."""
    if any(v["active"] for v in demo.get("/api/v1/calibrations").json()):
        return
    for camera in demo.get("/api/v1/cameras").json():
        r = httpx.put(f"{demo.console_url.rstrip('/')}/api/v1/cameras/{camera['sensor_id']}",
                      json={"extrinsics": camera["extrinsics"]}, timeout=10.0,
                      headers={"Authorization": f"Bearer {demo.admin_token}"})
        assert r.status_code == 200, r.text


def test_calibration_run_from_the_page_applies_and_rolls_back(demo: Demo, artifacts: Path) -> None:
    store_current_poses(demo)
    shot = artifacts / "console-calibration.png"
    result = run_browser("console-calibration", {"url": demo.console_url, "token": demo.admin_token,
                                                 "shot": str(shot)}, timeout_s=240.0)
    assert result["ok"], result.get("error")
    assert result["pageErrors"] == []
    # The form pre-fills the contract's defaults (duration has none: until stopped).
    defaults = CalibrationRunCreate.model_fields
    assert {k: float(v) for k, v in result["first"]["formDefaults"].items() if v} == {
        "height_min_m": defaults["height_min_m"].default, "height_max_m": defaults["height_max_m"].default}
    assert result["first"]["formDefaults"]["duration_s"] == ""
    later = result["later"]
    assert int(later["cycles"]) >= 2 > int(result["first"]["cycles"])
    assert later["plotPoints"] >= 2 and later["sigmaPoints"] >= 2, "one plot point per cycle"
    assert float(later["residual"]) > 0
    assert {cells[0] for cells in later["cameras"]} == set(SENSORS)
    covered = [cells[6] for cells in later["cameras"]]  # the image-covered column: a share, or – before any
    assert all(re.fullmatch(r"\d+ %|–", c) for c in covered) and any(c.endswith("%") for c in covered), covered

    # Applied: a new version, active while the page showed it; then rolled back to the one before.
    applied, before = result["applied"], result["activeBefore"]
    assert applied not in result["versionsBefore"] and applied in result["versionsAfter"]
    assert result["runsRow"][1] == "applied" and result["runsRow"][4] == str(applied)
    versions = demo.get("/api/v1/calibrations").json()
    active = [v["version"] for v in versions if v["active"]]
    assert active == [before] != [applied]
    run = next(v for v in versions if v["version"] == applied)
    assert run["source"] == "calibration_run"


def test_map_page_saves_a_snapshot_and_downloads_the_map(demo: Demo, artifacts: Path) -> None:
    shot = artifacts / "console-map.png"
    result = run_browser("console-map", {"url": demo.console_url, "token": demo.admin_token,
                                         "name": "from-the-page", "shot": str(shot)})
    assert result["ok"], result.get("error")
    assert result["pageErrors"] == []
    assert result["summary"].startswith("live map: ")
    snapshots = demo.get("/api/v1/map/snapshots").json()
    assert len(result["rows"]) == result["rowsBefore"] + 1 == len(snapshots)
    newest = snapshots[0]  # newest first, like the page
    assert newest["name"] == "from-the-page" and result["message"] == f"saved snapshot {newest['id']}"
    assert result["rows"][0]["id"] == newest["id"] and result["rows"][0]["cells"][1] == "from-the-page"

    download = result["download"]
    assert download["filename"].endswith(".ply") and download["header"].startswith("ply\n")
    header = download["header"][: download["header"].index("end_header\n") + len("end_header\n")]
    vertices = int(header.split("element vertex ")[1].split()[0])
    # The whole file arrived: the header, then one 16-byte record (x, y, z float32, rgb, label) each.
    assert download["bytes"] == len(header) + PLY_VERTEX_BYTES * vertices
