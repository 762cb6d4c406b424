"""`smartedge bench shelf`: the Shelf benchmark, live, through the real system.

Starts the backend (fusion pipeline) and five real sensor processes replaying the Shelf OpenPose
detections of frames 300–600 in real time (25 Hz) over WebSockets, with the feedback loop live
(or ignored by the sensors with --no-feedback). The backend logs every fused scene; afterwards the
fused poses are written in the data README's JSON-lines format and scored with its PCP protocol
on the frames that have ground truth in the data folder (300–450 here).
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

from api.joints import N_COCO
from api.rest import SceneState
from smartedge.bench.feedback_logs import read_feedback_logs
from smartedge.bench.pcp import joint_error_mm, load_ground_truth, pcp, pose_line
from smartedge.bench.report import percentiles, print_summary, print_table
from smartedge.bench.stalls import StallProbe, less_stalled_ms, stalls_text
from smartedge.orchestrate import API, ProcessGroup, free_port, register_sensor, smartedge_command, start_server

N_CAMERAS = 5
# Sensors connect (and the server learns their cameras) before frame 300 plays. Measured on the
# loaded 2-core machine: a sensor process needs 4.6–5.4 s from launch to connected at load 3–4,
# and more than 20 s at load 9–14 (every frame then played before any sensor was connected:
# 1 frameset, PCP 0). So the first attempt waits START_DELAY_S and, when not all sensors are
# connected 1 s before the first frame, the sensors are stopped and started again with twice
# the delay (at most START_ATTEMPTS times).
START_DELAY_S = 8.0
START_ATTEMPTS = 3
START_MARGIN_S = 1.0
GT_FILE = "gt_dev_frames_300_450.txt"
FIRST_FRAME, LAST_FRAME = 300, 600  # the standard test range
SHELF_FPS = 25.0
ACTORS = ("actor1", "actor2", "actor3")


def scene_predictions(scene_log: Path) -> dict[int, list[tuple[int, np.ndarray]]]:
    """Fused scenes → {Shelf frame: [(track id, COCO-17 joints (17, 3), NaN = unknown)]}.

    A frame fused more than once (a late view) keeps the scene with the most views.
    """
    best: dict[int, tuple[int, list[tuple[int, np.ndarray]]]] = {}
    for line in scene_log.read_text().splitlines():
        scene = SceneState.model_validate_json(line)
        if scene.source_frame is None:
            continue
        persons = []
        for p in scene.persons:
            joints = np.array([j if j is not None else [np.nan] * 3 for j in p.joints_xyz_m[:N_COCO]],
                              dtype=np.float64)
            persons.append((p.track_id, joints))
        n_views = len(scene.sensors_in_frameset)
        if scene.source_frame not in best or n_views >= best[scene.source_frame][0]:
            best[scene.source_frame] = (n_views, persons)
    return {frame: persons for frame, (_, persons) in sorted(best.items())}


def fusion_times_ms(scene_log: Path, key: str = "fusion_ms") -> list[float]:
    """Per-frameset fusion times from the scene log: wall ("fusion_ms") or thread CPU ("fusion_cpu_ms")."""
    out = []
    for line in scene_log.read_text().splitlines():
        ms = json.loads(line).get(key)
        if ms is not None:
            out.append(float(ms))
    return out


def feedback_latencies_ms(logs: list[Path]) -> list[float]:
    return feedback_latency_parts_ms(logs)["round_trip"]


def feedback_latency_parts_ms(logs: list[Path]) -> dict[str, list[float]]:
    """latency_parts_ms of the logs' records."""
    return latency_parts_ms(read_feedback_logs(logs))


def latency_parts_ms(records: list[dict[str, float]]) -> dict[str, list[float]]:
    """Each feedback's round trip (capture → arrival at its sensor) and its two halves at the fusion
    start (the feedback's server_time_s; one clock on loopback): capture → fusion (sensor
    perception, upload, frameset wait, pipeline queue) and fusion → arrival (fusion, encoding,
    download, the sensor's decoding)."""
    return {"round_trip": [r["round_trip_ms"] for r in records],
            "capture_to_fusion": [(r["server_time_s"] - r["source_capture_time_s"]) * 1e3 for r in records],
            "fusion_to_arrival": [(r["arrival_time_s"] - r["server_time_s"]) * 1e3 for r in records]}


def sensor_frames_dropped(log_dir: Path) -> int | None:
    """Frames the sensors captured but did not perceive (their final stats line), None without logs."""
    total, seen = 0, False
    for path in sorted(log_dir.glob("sensor-*.log")):
        for line in reversed(path.read_text(errors="replace").splitlines()):
            if line.startswith("{") and '"frames_dropped"' in line:
                total += int(json.loads(line)["frames_dropped"])
                seen = True
                break
    return total if seen else None


def sensors_connected(base_url: str) -> int:
    """How many sensors the server has a live socket from (its /health), 0 when it does not answer."""
    try:
        r = httpx.get(f"{base_url}{API}/health", timeout=1.0)
        return int(r.json().get("sensors_connected", 0)) if r.status_code == 200 else 0
    except (httpx.HTTPError, ValueError):
        return 0


def run_live(
    data: Path, work: Path, feedback: bool, first_frame: int = FIRST_FRAME, last_frame: int = LAST_FRAME
) -> tuple[Path, list[Path]]:
    """Backend + five sensors replaying frames first..last (inclusive); returns the scene log and
    the sensors' feedback logs."""
    admin = secrets.token_urlsafe(32)
    scene_log = work / "scenes.jsonl"
    scene_log.unlink(missing_ok=True)
    with ProcessGroup(work / "logs") as group:
        base_url = start_server(group, port=free_port(), data_dir=work / "server", admin_token=admin,
                                # PCP is scored per frame: a birth delay only loses frames.
                                pipeline="fusion", publish_after=1,
                                extra_env={"SMARTEDGE_SCENE_LOG_PATH": str(scene_log)})
        tokens = {}
        for cam in range(N_CAMERAS):
            sid = f"shelf_{cam}"
            tokens[sid] = secrets.token_urlsafe(24)
            register_sensor(base_url, admin, sid, tokens[sid])
        fb_logs = [work / f"{sid}.fb.jsonl" for sid in tokens]
        delay_s = START_DELAY_S
        for attempt in range(START_ATTEMPTS):
            t0 = time.time() + delay_s
            for cam, (sid, token) in enumerate(tokens.items()):
                fb_logs[cam].unlink(missing_ok=True)
                source = f"shelf:{data}:{cam}?start={first_frame}&end={last_frame}"
                cmd = ["sensor", "--server", base_url, "--id", sid, "--source", source,
                       "--t0", f"{t0:.6f}", "--feedback-log", str(fb_logs[cam])]
                group.start(f"sensor-{sid}", smartedge_command(*cmd, *([] if feedback else ["--no-feedback"])),
                            env={"SMARTEDGE_SENSOR_TOKEN": token})
            while time.time() < t0 - START_MARGIN_S and sensors_connected(base_url) < N_CAMERAS:
                time.sleep(0.2)
            if sensors_connected(base_url) >= N_CAMERAS or attempt == START_ATTEMPTS - 1:
                break
            print(f"bench shelf: sensors not connected {delay_s:.0f} s after launch (machine load "
                  f"{_load():.1f}); starting them again", file=sys.stderr, flush=True)
            for sid in tokens:
                group.stop(f"sensor-{sid}")
            gone_by = time.monotonic() + 15.0
            while sensors_connected(base_url) > 0 and time.monotonic() < gone_by:
                time.sleep(0.2)  # until the server has seen the old sockets close
            delay_s *= 2
        sensors = [n for n in group.procs if n.startswith("sensor-")]
        deadline = time.monotonic() + max(0.0, t0 - time.time()) + (last_frame - first_frame + 1) / SHELF_FPS + 60
        while any(group.procs[n].poll() is None for n in sensors):
            if time.monotonic() > deadline:
                raise RuntimeError("Shelf sensors did not finish in time")
            time.sleep(0.2)
        failed = [n for n in sensors if group.procs[n].returncode != 0]
        if failed:
            raise RuntimeError("\n".join(f"{n} failed:\n{group.tail(n)}" for n in failed))
        time.sleep(0.5)  # the last framesets reach the log
    return scene_log, fb_logs


def run_offline(
    data: Path, feedback: bool, first_frame: int = FIRST_FRAME, last_frame: int = LAST_FRAME,
    delay_frames: int = 1,
) -> tuple[dict[int, list[tuple[int, np.ndarray]]], list[float], list[float]]:
    """The same loop in one process, without sockets or timing noise: each camera's BottomUpPerception
    perceives frame k with the feedback of the frameset `delay_frames` earlier (or none), the
    FusionPipeline (published after 1 observation, as live) fuses the five views.

    Returns {Shelf frame: [(track id, COCO-17 joints (17, 3))]}, fusion wall ms and CPU ms per frameset.
    """
    from api.camera import CameraModel  # noqa: PLC0415 - the live benchmark needs none of these
    from api.messages import Feedback, Percepts  # noqa: PLC0415
    from edge_client.perception.bottomup import BottomUpPerception  # noqa: PLC0415
    from edge_client.sources.shelf import ShelfSource, load_calibration  # noqa: PLC0415
    from server.fusion.pipeline import FusionPipeline, FusionSettings  # noqa: PLC0415
    from server.fusion.types import Frameset, View  # noqa: PLC0415

    calib = load_calibration(data / "calibration.json")
    cams = {c: CameraModel(i, e.matrix()) for c, (i, e) in calib.items()}
    sources = {c: list(ShelfSource(data, c, first_frame, last_frame, realtime=False, t0=0.0).frames())
               for c in cams}
    perception = {c: BottomUpPerception() for c in cams}
    pipe = FusionPipeline(FusionSettings(min_hits_to_publish=1))
    delay_s = {c: delay_frames / SHELF_FPS for c in cams}
    sent: list[dict[str, Feedback]] = []
    predictions: dict[int, list[tuple[int, np.ndarray]]] = {}
    wall_ms, cpu_ms = [], []
    for k in range(last_frame - first_frame + 1):
        fb = sent[k - delay_frames] if feedback and k >= delay_frames else {}
        views = {}
        for c, frames in sources.items():
            f = frames[k]
            percepts = Percepts(frame_index=f.frame_index, capture_time_s=f.capture_time_s,
                                persons=perception[c].perceive(f, fb.get(c)), source_frame=f.source_frame)
            views[c] = View(c, percepts, f.capture_time_s)
        t = sources["0"][k].capture_time_s
        out = pipe.process(Frameset(k, t, views), cams, delay_s, t)
        cpu_ms.append(out.fusion_cpu_ms)
        wall_ms.append(out.fusion_ms)
        sent.append(out.feedback)
        predictions[first_frame + k] = [
            (p.track_id, np.array([j if j is not None else [np.nan] * 3 for j in p.joints_xyz_m[:N_COCO]],
                                  dtype=np.float64)) for p in out.scene.persons]
    return predictions, wall_ms, cpu_ms


def _load() -> float:
    return os.getloadavg()[0]


def main(args: argparse.Namespace) -> int:
    data = Path(args.data).resolve()
    if not (data / "calibration.json").is_file():
        print(f"no Shelf data at {data} (expected calibration.json, detection/, {GT_FILE})", file=sys.stderr)
        return 2
    feedback = not args.no_feedback
    # --offline: the in-process loop of run_offline instead of processes.
    offline = bool(args.offline)
    load_start = _load()
    latency_parts: dict[str, dict[str, float | None]] = {}
    dropped: int | None = None
    stalls: dict[str, object] | None = None
    latency_less_stalled: dict[str, float | None] = {}
    if offline:
        if not args.json:
            print(f"bench shelf: offline loop over frames 300–600 in one process, feedback "
                  f"{'on' if feedback else 'off'}", file=sys.stderr, flush=True)
        predictions, wall_ms, cpu_ms = run_offline(data, feedback)
        fusion, latency = percentiles(wall_ms), percentiles([])
    else:
        work = Path(tempfile.mkdtemp(prefix="smartedge-bench-shelf-"))
        if not args.json:
            print(f"bench shelf: 5 sensor processes replaying frames 300–600, feedback "
                  f"{'on' if feedback else 'off'}, work dir {work}", file=sys.stderr, flush=True)
        with StallProbe() as probe:  # when the machine itself ran nothing (context for the tail)
            scene_log, fb_logs = run_live(data, work, feedback)
        predictions = scene_predictions(scene_log)
        records = read_feedback_logs(fb_logs)
        parts = latency_parts_ms(records)
        fusion, latency = percentiles(fusion_times_ms(scene_log)), percentiles(parts["round_trip"])
        latency_parts = {k: percentiles(v) for k, v in parts.items() if k != "round_trip"}
        if probe.stalls is not None:
            stalls = probe.stalls.summary()
            if probe.stalls.realtime:  # else the gaps hold our own load too: nothing to take out
                latency_less_stalled = percentiles(less_stalled_ms(
                    parts["round_trip"], [r["arrival_time_s"] for r in records], probe.stalls))
        cpu_ms = fusion_times_ms(scene_log, "fusion_cpu_ms")
        dropped = sensor_frames_dropped(work / "logs")
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            for frame, persons in predictions.items():
                f.write(pose_line(frame, persons) + "\n")
    gt_path = data / GT_FILE
    gt = load_ground_truth(gt_path) if gt_path.exists() else None
    scores = pcp(predictions, gt) if gt is not None else \
        {"actor1": None, "actor2": None, "actor3": None, "avg": None}
    # PCP only tells a limb on one side of half its length from the other; runs that tie on it
    # (feedback on and off on Shelf 300-450) still differ in how far the joints are.
    joint_error = None if gt is None else {
        k: round(v, 2) if isinstance(v, float) else v for k, v in joint_error_mm(predictions, gt).items()}
    # The machine's 1-minute load average before and after: live figures from a machine loaded far
    # beyond its 2 cores (lost framesets, late views) are told apart from regressions by it.
    summary = {"pcp": scores, "fusion_ms": fusion, "feedback_latency_ms": latency, "feedback": feedback,
               "framesets": len(predictions), "load_avg": [round(load_start, 1), round(_load(), 1)],
               "joint_error_mm": joint_error}
    # The fusion thread's CPU time beside the wall time, which a loaded machine inflates.
    summary["fusion_cpu_ms"] = percentiles(cpu_ms) if cpu_ms else None
    if offline:
        summary["offline"] = True
    else:  # where the round trip goes, and the frames the loaded sensors could not perceive
        summary["feedback_latency_parts_ms"] = latency_parts
        summary["sensor_frames_dropped"] = dropped
        summary["machine_stalls"] = stalls
        # The round trips less the machine's stalls inside each (smartedge.bench.stalls).
        summary["feedback_latency_less_stalled_ms"] = latency_less_stalled or None
    if not args.json:
        def fmt(v: float | None) -> str:
            return "—" if v is None else f"{v:.1f}"

        print_table([
            ("PCP actor1 / actor2 / actor3", " / ".join(fmt(scores[a]) for a in ACTORS)),
            ("PCP average", f"{fmt(scores['avg'])} (published: 96.9 without / 97.4 with feedback)"),
            ("mean 3D joint error mm (scored actors)", "—" if joint_error is None else fmt(joint_error["all"])),
            ("fusion ms p50 / p95", f"{fusion['p50']} / {fusion['p95']} (target ≤ 5 / ≤ 10)"),
            ("fusion CPU ms p50 / p95", "—" if summary["fusion_cpu_ms"] is None else
             f"{summary['fusion_cpu_ms']['p50']} / {summary['fusion_cpu_ms']['p95']}"),
            ("feedback latency ms p50 / p95", f"{latency['p50']} / {latency['p95']} (target p95 ≤ 30)"),
            *([] if offline else [
                ("capture→fusion / fusion→arrival p95 ms",
                 " / ".join(fmt(latency_parts[k]["p95"]) for k in ("capture_to_fusion", "fusion_to_arrival"))),
                ("sensor frames dropped", str(dropped)),
                ("feedback latency less machine stalls p50 / p95 ms",
                 f"{latency_less_stalled.get('p50')} / {latency_less_stalled.get('p95')}"),
                ("machine stalled (probe during the run)", stalls_text(stalls))]),
            ("framesets scored", str(len(predictions))),
            ("feedback", "on" if feedback else "off"),
        ], "smartedge bench shelf")
    print_summary(summary)
    return 0
