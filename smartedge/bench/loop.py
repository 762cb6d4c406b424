"""`smartedge bench loop`: the real sensor ⇄ backend loop over loopback.

Starts the backend and N real sensor processes (simulated cameras), streams for `--duration`
seconds and measures: percepts accepted by the backend vs produced by the sensors, bytes per
person per frame in both encodings (the sensors' own recordings re-encoded exactly as the socket
does), capture → feedback-arrival latency at the sensors, and the backend's CPU use.
"""

from __future__ import annotations

import argparse
import json
import math
import secrets
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import psutil

from api.codec import encode
from api.messages import Encoding, Percepts
from edge_client.recording import iter_percepts
from smartedge.bench.feedback_logs import read_feedback_logs
from smartedge.bench.report import percentiles, print_summary, print_table
from smartedge.bench.stalls import StallProbe, less_stalled_ms, stalls_text
from smartedge.orchestrate import (
    API,
    ProcessGroup,
    free_port,
    register_sensor,
    smartedge_command,
    start_server,
)

STARTUP_TIMEOUT_S = 90.0  # for every sensor to connect and stream
SETTLE_S = 1.0  # after that, before latency and CPU count (the last start-ups finish)


def _bytes_per_person(recorded: list[list[Percepts]]) -> dict[str, float | None]:
    sizes = {Encoding.json: 0, Encoding.msgpack: 0}
    persons = 0
    for percepts in (pc for rec in recorded for pc in rec):
        if not percepts.persons:
            continue
        persons += len(percepts.persons)
        for enc in sizes:
            payload = encode(percepts, enc)
            sizes[enc] += len(payload.encode() if isinstance(payload, str) else payload)
    return {"json": round(sizes[Encoding.json] / persons, 1) if persons else None,
            "binary": round(sizes[Encoding.msgpack] / persons, 1) if persons else None}


def _window_records(logs: list[Path], from_capture_s: float, to_capture_s: float) -> list[list[dict[str, float]]]:
    """Each sensor's feedback records (one list per log) for the percepts captured in
    [from_capture_s, to_capture_s)."""
    return [[r for r in read_feedback_logs([path]) if from_capture_s <= r["source_capture_time_s"] < to_capture_s]
            for path in logs]


def _latency_split_ms(built_s: list[dict[float, float]],
                      records: list[list[dict[str, float]]]) -> dict[str, dict[str, float | None]]:
    """Where the round trips of each sensor's feedback records went (all clocks are this
    machine's): `sensor` capture → percepts built (built_s per sensor: capture → the recording's
    sent_time_s), `backend` → the feedback built (socket up, the frameset waiting for the
    instant's last view, the pipeline), `down` → feedback arrival at the sensor."""
    split: dict[str, list[float]] = {"sensor": [], "backend": [], "down": []}
    for built, sensor_records in zip(built_s, records, strict=True):
        for fb in sensor_records:
            capture_s = fb["source_capture_time_s"]
            if capture_s not in built:
                continue
            split["sensor"].append((built[capture_s] - capture_s) * 1e3)
            split["backend"].append((fb["server_time_s"] - built[capture_s]) * 1e3)
            split["down"].append((fb["arrival_time_s"] - fb["server_time_s"]) * 1e3)
    return {k: percentiles(v) for k, v in split.items()}


def _wait_streaming(base_url: str, admin: str, sensor_ids: list[str], group: ProcessGroup,
                    sensors_timeout_s: float) -> None:
    """Until the backend has percepts from every sensor (a sensor process that died raises)."""
    deadline = time.monotonic() + sensors_timeout_s
    waiting = set(sensor_ids)
    while waiting:
        dead = [n for n, p in group.procs.items() if n.startswith("sensor-") and p.poll() is not None]
        if dead:
            raise RuntimeError(f"{dead[0]} exited before streaming:\n{group.tail(dead[0])}")
        if time.monotonic() > deadline:
            raise TimeoutError(f"sensors not streaming after {sensors_timeout_s:.0f} s: {sorted(waiting)}")
        infos = httpx.get(f"{base_url}{API}/sensors", headers={"Authorization": f"Bearer {admin}"},
                          timeout=10).json()
        waiting -= {i["sensor_id"] for i in infos if i["connected"] and i["percepts_total"] > 0}
        time.sleep(0.2)


def _sensor_summaries(logs: list[Path]) -> list[dict[str, object]]:
    """The JSON summary each sensor process prints as its last line (edge_client.daemon)."""
    out = []
    for path in logs:
        lines = path.read_text(errors="replace").splitlines() if path.exists() else []
        for line in reversed(lines):
            if line.startswith("{"):
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:
                    pass
                break
    return out


def _cpu_ms_per_frame(summaries: list[dict[str, object]]) -> dict[str, float | None]:
    values = [float(v) for s in summaries if isinstance(v := s.get("cpu_ms_per_frame"), int | float)]
    if not values:
        return {"mean": None, "max": None}
    return {"mean": round(sum(values) / len(values), 3), "max": round(max(values), 3)}


def main(args: argparse.Namespace) -> int:
    from edge_client.sim.world import World

    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="smartedge-bench-loop-"))
    if (work / "server").exists():
        # Its store holds the last run's sensor tokens: the new sensors would be refused.
        print(f"bench loop: {work} already holds a run (server/); give --keep a new or empty folder",
              file=sys.stderr)
        return 2
    work.mkdir(parents=True, exist_ok=True)
    world = World("room", args.persons, seed=1, n_cameras=args.sensors)
    camera_ids = sorted(world.cameras, key=lambda c: int(c.split("_")[-1]))[: args.sensors]
    admin = secrets.token_urlsafe(32)
    epoch_s = math.floor(time.time())
    print(f"bench loop: {args.sensors} sensors × {args.rate:g} Hz, {args.persons} persons, "
          f"{args.duration:g} s, pipeline {args.pipeline}, work dir {work}", file=sys.stderr, flush=True)
    with ProcessGroup(work / "logs") as group:
        base_url = start_server(group, port=free_port(), data_dir=work / "server", admin_token=admin,
                                pipeline=args.pipeline)
        server_proc = psutil.Process(group.procs["server"].pid)
        tokens = {cid: secrets.token_urlsafe(24) for cid in camera_ids}
        for cid in camera_ids:
            register_sensor(base_url, admin, cid, tokens[cid])
            cam_file = work / f"{cid}.json"
            cam_file.write_text(json.dumps(world.camera_file_dict(cid)))
            group.start(f"sensor-{cid}", smartedge_command(
                "sensor", "--server", base_url, "--id", cid, "--camera", str(cam_file),
                "--source", f"sim:room?persons={args.persons}&seed=1&cameras={args.sensors}",
                "--rate", str(args.rate), "--sim-epoch", str(epoch_s), "--encoding", args.encoding,
                "--duration", str(args.duration + STARTUP_TIMEOUT_S + 30.0), "--record", str(work / f"{cid}.rec.jsonl"),
                "--feedback-log", str(work / f"{cid}.fb.jsonl")),
                env={"SMARTEDGE_SENSOR_TOKEN": tokens[cid]})
        # Measure only once every sensor streams: 16 processes starting (imports, world, connect)
        # take seconds of CPU on two cores, and a fixed warm-up counted that start-up as latency.
        _wait_streaming(base_url, admin, camera_ids, group, sensors_timeout_s=STARTUP_TIMEOUT_S)
        time.sleep(SETTLE_S)
        # Through the window: when the machine itself ran nothing (context for the tail).
        with StallProbe() as probe:
            started_s = time.time()
            server_proc.cpu_percent(None)
            cpu_t0 = time.monotonic()
            sensors = [n for n in group.procs if n.startswith("sensor-")]
            while time.monotonic() - cpu_t0 < args.duration and any(group.procs[n].poll() is None for n in sensors):
                time.sleep(0.1)
            cpu_percent = server_proc.cpu_percent(None)
            cpu_window_s = time.monotonic() - cpu_t0
            stopped_s = time.time()
            time.sleep(0.2)  # the last round trips of the window end inside the probe's span
        for n in sensors:  # all at once, so they shut down in parallel
            if group.procs[n].poll() is None:
                group.procs[n].send_signal(signal.SIGINT)
        for n in sensors:
            try:
                group.procs[n].wait(15.0)
            except subprocess.TimeoutExpired:
                group.procs[n].kill()
                group.procs[n].wait()
        failed = [n for n in sensors if group.procs[n].returncode not in (0, None)]
        time.sleep(0.5)  # let the last percepts land
        infos = httpx.get(f"{base_url}{API}/sensors", headers={"Authorization": f"Bearer {admin}"},
                          timeout=10).json()
    if failed:
        for name in failed:
            print(f"{name} failed:\n{group.tail(name)}", file=sys.stderr)
    accepted = sum(i["percepts_total"] for i in infos if i["sensor_id"] in tokens)
    # The sensors' recordings, read once: what they produced, its sizes, when each was built.
    recorded = [list(iter_percepts(p)) if p.exists() else []
                for p in (work / f"{cid}.rec.jsonl" for cid in camera_ids)]
    captures = [pc.capture_time_s for rec in recorded for pc in rec]
    produced = len(captures)
    sent_window = sum(1 for t in captures if started_s <= t < stopped_s)
    fb_logs = [work / f"{cid}.fb.jsonl" for cid in camera_ids]
    # The feedback logs, read once: the window's round trips, their arrivals and their split.
    window = _window_records(fb_logs, started_s, stopped_s)
    round_trip_ms = [r["round_trip_ms"] for sensor in window for r in sensor]
    arrival_s = [r["arrival_time_s"] for sensor in window for r in sensor]
    latency = percentiles(round_trip_ms)
    stalls = probe.stalls
    if stalls is not None:  # beside the sensors' logs, for reading a tail against the stalls
        stalls.save(work / "stalls.json")
    # Only a real-time probe's gaps are the machine's alone (else they hold our own load too).
    latency_less_stalled = percentiles(less_stalled_ms(round_trip_ms, arrival_s, stalls)
                                       if stalls is not None and stalls.realtime else [])
    split = _latency_split_ms([{pc.capture_time_s: pc.sent_time_s for pc in rec} for rec in recorded], window)
    bpp = _bytes_per_person(recorded)
    sensor_summaries = _sensor_summaries([work / "logs" / f"sensor-{cid}.log" for cid in camera_ids])
    sensor_cpu = _cpu_ms_per_frame(sensor_summaries)
    feedback_received = sum(int(s.get("link", {}).get("feedback_received", 0))  # type: ignore[union-attr]
                            for s in sensor_summaries)
    summary = {
        "sensors": args.sensors, "rate_hz": args.rate, "persons": args.persons, "duration_s": args.duration,
        "pipeline": args.pipeline, "percepts_sent": produced, "percepts_accepted": accepted,
        "accepted_ratio": round(accepted / produced, 4) if produced else None,
        "bytes_per_person_frame": bpp,
        "feedback_latency_ms": latency,
        # The same round trips less the machine's stalls inside each (smartedge.bench.stalls).
        "feedback_latency_less_stalled_ms": latency_less_stalled,
        "latency_split_ms": split,
        "server_cpu_percent": round(cpu_percent, 1),
        # CPU of one sensor process per perceived frame (all its threads): what 16 × 30 Hz costs.
        "sensor_cpu_ms_per_frame": sensor_cpu,
        # Feedback messages that reached the sensors per percept they sent (1.0: every view fused).
        "feedback_per_percept": round(feedback_received / produced, 4) if produced else None,
        "sensors_failed": len(failed),
        "machine_stalls": stalls.summary() if stalls else None,
    }
    print_table([
        ("percepts sent / accepted", f"{produced} / {accepted} ({summary['accepted_ratio']})"),
        ("percepts/s sent in the window", f"{sent_window / max(stopped_s - started_s, 1e-9):.0f}"),
        ("bytes per person-frame json", f"{bpp['json']}"),
        ("bytes per person-frame msgpack", f"{bpp['binary']} (target ≤ 400)"),
        ("feedback latency p50 / p95 ms", f"{latency['p50']} / {latency['p95']} (target p95 ≤ 20)"),
        *[(f"  of which {part} p50 / p95 ms", f"{v['p50']} / {v['p95']}") for part, v in split.items()],
        ("  less machine stalls p50 / p95 ms", f"{latency_less_stalled['p50']} / {latency_less_stalled['p95']}"),
        ("server CPU %", f"{cpu_percent:.1f} over {cpu_window_s:.1f} s (100 % = one core)"),
        ("sensor CPU ms/frame mean / max", f"{sensor_cpu['mean']} / {sensor_cpu['max']}"),
        ("feedback per percept sent", f"{summary['feedback_per_percept']}"),
        ("sensor processes failed", str(len(failed))),
        ("machine stalled (probe during the window)", stalls_text(summary["machine_stalls"])),
    ], "smartedge bench loop")
    print_summary(summary)
    return 1 if failed or not produced else 0
