"""The sensor command line: --help, argument errors, and a real process stopped by SIGINT."""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import sys
from pathlib import Path

import pytest
from edge_fake_backend import FakeBackend, wait_until
from edge_samples import INTRINSICS, person

from api.camera_file import save_camera_file
from api.messages import Bye, Hello, Percepts
from edge_client.cli import add_sensor_arguments, main, run_from_args, settings_from_args
from edge_client.recording import PerceptRecorder, RecordingHeader

REPO = Path(__file__).resolve().parents[2]


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="smartedge sensor")
    add_sensor_arguments(p)
    return p


def recording(path: Path, n: int = 200, rate_hz: float = 50.0) -> Path:
    with PerceptRecorder(path, RecordingHeader("cam_0", INTRINSICS)) as rec:
        for k in range(n):
            rec.write(Percepts(frame_index=k, capture_time_s=100.0 + k / rate_hz, persons=[person(k % 7)]))
    return path


def test_help_documents_the_sources(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        parser().parse_args(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    for text in ("--server", "--id", "--token", "--source", "--camera", "--encoding", "--record",
                 "--duration", "--feedback-log", "--sim-epoch", "sim:<scene>", "replay:<path>",
                 "shelf:<dir>:<cam>", "SMARTEDGE_SENSOR_TOKEN"):
        assert text in out


def test_settings_from_flags_and_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SMARTEDGE_SENSOR_TOKEN", "from-env")
    args = parser().parse_args(["--server", "http://h:1", "--id", "cam_2", "--source", "sim:room",
                                "--encoding", "json", "--buffer", "10"])
    s = settings_from_args(args)
    assert (s.server_url, s.sensor_id, s.token, s.encoding.value, s.buffer_max_percepts) == \
        ("http://h:1", "cam_2", "from-env", "json", 10)


@pytest.mark.parametrize(("argv", "message"), [
    (["--id", "cam_0", "--source", "nowhere:1"], "unknown source"),
    (["--id", "bad id!", "--source", "sim:room"], "--id"),
    (["--source", "sim:room"], "--id"),
    (["--id", "cam_0", "--source", "sim:room", "--camera", "/nonexistent.yaml"], "camera file not found"),
])
def test_bad_arguments_exit_2_with_a_reason(argv: list[str], message: str,
                                            capsys: pytest.CaptureFixture[str],
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("SMARTEDGE_SENSOR_SENSOR_ID", raising=False)
    assert run_from_args(parser().parse_args(argv)) == 2
    assert message in capsys.readouterr().err


def test_main_runs_a_replay_with_a_camera_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = recording(tmp_path / "in.jsonl", n=5)
    save_camera_file(tmp_path / "cam.yaml", INTRINSICS.scaled_to(320, 240))
    # Nobody listens on port 9: the sensor runs autonomously and records what it would have sent.
    code = main(["--server", "http://127.0.0.1:9", "--id", "cam_0", "--token", "t", "--source",
                 f"replay:{rec}", "--camera", str(tmp_path / "cam.yaml"),
                 "--record", str(tmp_path / "out.jsonl")])
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["frames_perceived"] + summary["frames_dropped"] == 5
    assert summary["percepts_recorded"] == summary["frames_perceived"] >= 1
    header = json.loads((tmp_path / "out.jsonl").read_text().splitlines()[0])
    assert header["intrinsics"]["width_px"] == 320, "the camera file's intrinsics are announced"


def test_a_sensor_process_streams_and_says_bye_on_sigint(tmp_path: Path) -> None:
    rec = recording(tmp_path / "in.jsonl")

    async def scenario() -> tuple[FakeBackend, int, str, str]:
        backend = FakeBackend(token="secret-token")
        await backend.start()
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "edge_client.cli", "--server", backend.url, "--id", "cam_0",
            "--source", f"replay:{rec}", "--encoding", "msgpack",
            "--feedback-log", str(tmp_path / "fb.jsonl"),
            cwd=REPO, env={"SMARTEDGE_SENSOR_TOKEN": "secret-token", "PATH": "/usr/bin:/bin"},
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
        try:
            await wait_until(lambda: len(backend.messages(Percepts)) >= 10, timeout_s=20.0,
                             what="percepts from the sensor process")
            proc.send_signal(signal.SIGINT)
            out, err = await asyncio.wait_for(proc.communicate(), 10.0)
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
        await backend.stop()
        assert proc.returncode is not None
        return backend, proc.returncode, out.decode(), err.decode()

    backend, code, out, err = asyncio.run(scenario())
    assert code == 0, err
    assert isinstance(backend.received[0].message, Hello)
    assert isinstance(backend.received[-1].message, Bye)
    assert "signal SIGINT" in backend.received[-1].message.reason
    assert all(not r.text_frame for r in backend.received[1:]), "msgpack after the hello"
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["frames_perceived"] >= 10
    assert summary["link"]["percepts_sent"] == len(backend.messages(Percepts))
    logged = (tmp_path / "fb.jsonl").read_text().splitlines()
    assert len(logged) == summary["link"]["feedback_received"] >= 9
