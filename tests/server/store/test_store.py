"""Store round-trips through the service functions."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from server_factories import INTRINSICS, pose
from sqlalchemy.orm import Session

from api.messages import SensorKind
from api.rest import CameraUpdate
from server.auth import verify_token
from server.store.calibrations import (
    UnknownCalibrationError,
    activate_calibration,
    active_extrinsics,
    calibration_info,
    create_calibration_version,
    list_calibrations,
)
from server.store.cameras import (
    UnknownSensorError,
    camera_info,
    camera_infos,
    get_camera_row,
    update_camera,
    upsert_camera,
)
from server.store.db import make_engine, make_session_factory, session_scope
from server.store.maps import get_map_snapshot, list_map_snapshots, save_map_snapshot
from server.store.migrate import upgrade_to_head
from server.store.sensors import SensorExistsError, get_sensor, list_sensors, register_sensor


@pytest.fixture
def session(tmp_path: Path) -> Iterator[Session]:
    url = f"sqlite:///{tmp_path / 'store.db'}"
    upgrade_to_head(url)
    engine = make_engine(url)
    with session_scope(make_session_factory(engine)) as s:
        yield s
    engine.dispose()


def test_sensor_round_trip_stores_only_a_hash(session: Session) -> None:
    register_sensor(session, "cam1", SensorKind.static, "token-of-cam1-0123456789")
    register_sensor(session, "bot", SensorKind.robot, "token-of-bot-0123456789")
    row = get_sensor(session, "cam1")
    assert row is not None and row.kind == "static"
    assert "token-of-cam1" not in row.token_hash
    assert verify_token("token-of-cam1-0123456789", row.token_hash)
    assert not verify_token("token-of-bot-0123456789", row.token_hash)
    assert [r.id for r in list_sensors(session)] == ["bot", "cam1"]
    with pytest.raises(SensorExistsError):
        register_sensor(session, "cam1", SensorKind.static, "another-token-0123456789")


def test_camera_uses_guess_until_a_calibration_exists(session: Session) -> None:
    register_sensor(session, "cam1", SensorKind.static, "t" * 20)
    upsert_camera(session, "cam1", INTRINSICS, pose(1.0))
    info = camera_info(session, "cam1")
    assert info is not None and info.intrinsics == INTRINSICS
    assert info.extrinsics == pose(1.0) and info.calibration_version is None
    v = create_calibration_version(session, {"cam1": pose(2.0)}, source="test", residual_px=1.5)
    info = camera_info(session, "cam1")
    assert info is not None and info.extrinsics == pose(2.0) and info.calibration_version == v.version
    upsert_camera(session, "cam1")  # nothing given: nothing lost
    assert camera_info(session, "cam1").intrinsics == INTRINSICS  # type: ignore[union-attr]
    assert camera_info(session, "ghost") is None
    assert [c.sensor_id for c in camera_infos(session)] == ["cam1"]


def test_a_stored_lens_with_distortion_past_the_fifth_reads_as_it_was_used(
    session: Session, caplog: pytest.LogCaptureFixture,
) -> None:
    register_sensor(session, "cam1", SensorKind.static, "t" * 20)
    upsert_camera(session, "cam1", INTRINSICS)
    row = get_camera_row(session, "cam1")
    assert row is not None
    row.intrinsics = {**INTRINSICS.model_dump(mode="json"), "distortion": [*INTRINSICS.distortion, 0.3, 0.0, 0.0]}
    session.flush()  # as stored before such coefficients were refused
    with caplog.at_level(logging.WARNING):
        info = camera_info(session, "cam1")
    assert info is not None and info.intrinsics == INTRINSICS
    assert "camera_distortion_truncated sensor=cam1" in caplog.text


def test_calibration_versions_activate_exclusively_and_roll_back(session: Session) -> None:
    v1 = create_calibration_version(session, {"a": pose(1.0)}, source="guess").version
    v2 = create_calibration_version(session, {"a": pose(2.0)}, source="auto", residual_px=0.8,
                                    note="people walked").version
    assert v2 > v1
    version, extr = active_extrinsics(session)
    assert version == v2 and np.allclose(extr["a"].matrix(), pose(2.0).matrix())
    activate_calibration(session, v1)
    assert [(r.version, r.active) for r in list_calibrations(session)] == [(v1, True), (v2, False)]
    info = calibration_info(list_calibrations(session)[1])
    assert info.residual_px == 0.8 and info.note == "people walked" and info.extrinsics["a"] == pose(2.0)
    with pytest.raises(UnknownCalibrationError):
        activate_calibration(session, 999)


def test_times_read_back_from_the_store_keep_their_zone(session: Session) -> None:
    made = calibration_info(create_calibration_version(session, {"a": pose(1.0)}, source="guess"))
    save_map_snapshot(session, "empty", b"")
    session.commit()
    session.expire_all()  # read the rows again, not the objects just made
    listed = calibration_info(list_calibrations(session)[0])
    assert listed.created_at == made.created_at and listed.created_at.endswith("+00:00")
    assert list_map_snapshots(session)[0].created_at.utcoffset() is not None


def test_camera_update_with_extrinsics_makes_a_new_active_version(session: Session) -> None:
    for sid in ("a", "b"):
        register_sensor(session, sid, SensorKind.static, "t" * 20)
        upsert_camera(session, sid, INTRINSICS)
    assert update_camera(session, "a", CameraUpdate(extrinsics=pose(1.0)))
    assert update_camera(session, "b", CameraUpdate(extrinsics=pose(3.0)))
    version, extr = active_extrinsics(session)
    assert version == 2 and set(extr) == {"a", "b"}  # b's update kept a's pose
    assert not update_camera(session, "a", CameraUpdate(intrinsics=INTRINSICS.scaled_to(320, 240)))
    assert camera_info(session, "a").intrinsics.width_px == 320  # type: ignore[union-attr]
    with pytest.raises(UnknownSensorError):
        update_camera(session, "ghost", CameraUpdate(extrinsics=pose(0.0)))


def test_map_snapshot_round_trip(session: Session) -> None:
    first = save_map_snapshot(session, "empty building", b"\x00\x01" * 1000, {"voxel_m": 0.1})
    second = save_map_snapshot(session, "after walk", b"\x02")
    assert [r.id for r in list_map_snapshots(session)] == [second, first]
    row = get_map_snapshot(session, first)
    assert row is not None and row.blob == b"\x00\x01" * 1000 and row.meta == {"voxel_m": 0.1}
    assert get_map_snapshot(session, 12345) is None
