"""`smartedge` — one command for the backend, the sensors, the demo and the benchmarks.

Subcommands import their modules lazily so `smartedge --help` stays instant.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
from collections.abc import Sequence


def _server(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("server", help="run the FastAPI backend (REST + sensor WebSockets + 3D view)",
                       description="Run the backend. Every option also reads SMARTEDGE_<NAME> from the "
                                   "environment (e.g. SMARTEDGE_ADMIN_TOKEN).")
    p.add_argument("--host", default=None, help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="REST/WebSocket port (default 8000)")
    p.add_argument("--data-dir", default=None, help="folder for the SQLite store and the admin token")
    p.add_argument("--database-url", default=None, help="SQLAlchemy URL (default sqlite in --data-dir)")
    p.add_argument("--pipeline", choices=["fusion", "passthrough"], default=None,
                   help="fusion: 3D pose fusion with feedback; passthrough: the trivial loop (benchmarks)")
    p.add_argument("--dashboard-port", type=int, default=None, help="viser 3D view port (0 = off)")
    p.add_argument("--publish-after", type=int, default=None, metavar="N",
                   help="report a new track after N observations (default 11, the published system's; "
                        "benchmarks scored per frame use 1)")
    p.set_defaults(func=lambda a: __import__("smartedge.commands", fromlist=["x"]).run_server(a))


def _sensor(sub: argparse._SubParsersAction, wanted: bool) -> None:
    p = sub.add_parser("sensor", help="run one edge sensor: source → perception → backend link",
                       description="Run one smart edge sensor. It never sends images: only percepts.")
    if not wanted:
        return
    from edge_client.cli import add_sensor_arguments, run_from_args

    add_sensor_arguments(p)
    p.set_defaults(func=run_from_args)


def _demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="server + 3D view + simulated sensors on this machine",
                       description="Start the backend, its 3D view and simulated sensors watching a "
                                   "simulated room; prints the URLs; Ctrl-C stops everything.")
    p.add_argument("--port", type=int, default=8000, help="console/REST port (default 8000)")
    p.add_argument("--viewer-port", type=int, default=8080, help="3D view port (default 8080)")
    p.add_argument("--sensors", type=int, default=6, help="simulated cameras (4–16, default 6)")
    p.add_argument("--persons", type=int, default=3, help="simulated people (default 3)")
    p.add_argument("--scene", default="room", choices=["room", "lab"], help="simulated space")
    p.add_argument("--rate", type=float, default=15.0, help="sensor frame rate, Hz (default 15)")
    p.add_argument("--seed", type=int, default=1, help="world seed (default 1)")
    p.add_argument("--duration", type=float, default=None, help="stop by itself after S seconds")
    p.add_argument("--data-dir", default="data/demo", help="store folder (default data/demo)")
    p.add_argument("--attach", metavar="URL", default=None,
                   help="run only the simulated sensors against an existing backend (admin token from "
                        "SMARTEDGE_ADMIN_TOKEN)")
    p.set_defaults(func=lambda a: __import__("smartedge.demo", fromlist=["x"]).run_demo(a))


def _bench(sub: argparse._SubParsersAction, wanted_bench: str | None) -> None:
    p = sub.add_parser("bench", help="benchmarks: each prints a table and a last line of JSON")
    bsub = p.add_subparsers(dest="bench", required=True, metavar="BENCH")

    loop = bsub.add_parser("loop", help="sensor ⇄ backend loop: throughput, bytes, feedback latency, CPU")
    loop.add_argument("--sensors", type=int, default=16)
    loop.add_argument("--rate", type=float, default=30.0, help="Hz per sensor")
    loop.add_argument("--persons", type=int, default=6)
    loop.add_argument("--duration", type=float, default=20.0, help="seconds of streaming")
    loop.add_argument("--encoding", choices=["msgpack", "json"], default="msgpack",
                      help="socket encoding the sensors use (both are sized from the recordings)")
    loop.add_argument("--pipeline", choices=["passthrough", "fusion"], default="passthrough")
    loop.add_argument("--keep", default=None,
                      help="keep logs, recordings and the stall probe's gaps in this (new or empty) folder")
    loop.set_defaults(func=lambda a: __import__("smartedge.bench.loop", fromlist=["x"]).main(a))

    shelf = bsub.add_parser("shelf", help="Shelf benchmark: PCP, fusion time, feedback latency, live")
    shelf.add_argument("--data", default="../shared/data/shelf", help="Shelf folder")
    shelf.add_argument("--no-feedback", action="store_true", help="run with the feedback loop off")
    shelf.add_argument("--out", default=None, help="write fused poses as JSON lines")
    shelf.add_argument("--json", action="store_true", help="print only the JSON summary")
    shelf.add_argument("--offline", action="store_true",
                       help="the same perception ⇄ fusion loop in one process, no sockets (deterministic; "
                            "reports the fusion thread's CPU time)")
    shelf.set_defaults(func=lambda a: __import__("smartedge.bench.shelf", fromlist=["x"]).main(a))

    for name, help_text in (
        ("edge", "edge perception on real images: per-stage latency and frames/s"),
        ("calib", "online extrinsic calibration on the simulated lab and Shelf: pose and reprojection errors"),
        ("map", "semantic voxel map: points/s, rays/s, IoU vs truth, carving, occlusion-aware 2D error"),
    ):
        bench_p = bsub.add_parser(name, help=help_text)
        if wanted_bench in (None, name):  # its module (onnxruntime, numba) loads only when asked for
            module = importlib.import_module(f"smartedge.bench.{name}")
            module.add_arguments(bench_p)
            bench_p.set_defaults(func=module.main)

    sim = bsub.add_parser("sim", help="simulated world: MPJPE, ID switches, framesets/s, 2D error")
    sim.add_argument("--cameras", type=int, default=16)
    sim.add_argument("--persons", type=int, default=6)
    sim.add_argument("--frames", type=int, default=300)
    sim.add_argument("--seed", type=int, default=1)
    sim.add_argument("--scene", default="room", choices=["room", "lab"])
    sim.set_defaults(func=lambda a: __import__("smartedge.bench.sim", fromlist=["x"]).main(a))


def _detect(sub: argparse._SubParsersAction, wanted: bool) -> None:
    p = sub.add_parser("detect", help="run the sensor's person detector and pose model on still images",
                       description="Detect persons and their 17 COCO keypoints in images (greyscale works).")
    if not wanted:
        return
    from edge_client.detect_cli import add_detect_arguments, run_detect

    add_detect_arguments(p)
    p.set_defaults(func=run_detect)


def _calibrate(sub: argparse._SubParsersAction) -> None:
    from smartedge.calibrate_cli import EPILOG, add_calibrate_arguments

    p = sub.add_parser("calibrate", help="refine every camera pose from the people walking through (live)",
                       description="Start an online calibration run on a backend, show its progress, apply it.",
                       epilog=EPILOG)
    add_calibrate_arguments(p)

    def run(a: argparse.Namespace) -> int:
        from smartedge.calibrate_cli import run_calibrate

        return run_calibrate(a)

    p.set_defaults(func=run)


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The full parser; given the command line, only the chosen command's heavy modules (onnxruntime,
    numba: about 0.6–1.1 s CPU each) are imported to add its options, so every other command starts fast."""
    words = None if argv is None else [w for w in argv if not w.startswith("-")]
    command = None if words is None else (words[0] if words else "")
    bench = None if words is None else (words[1] if len(words) > 1 and command == "bench" else "")
    parser = argparse.ArgumentParser(
        prog="smartedge",
        description="Smart edge sensors and the backend that fuses their percepts into one live 3D "
                    "semantic scene model, with semantic feedback to every sensor.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _server(sub)
    _sensor(sub, command in (None, "sensor"))
    _demo(sub)
    _bench(sub, bench)
    _detect(sub, command in (None, "detect"))
    _calibrate(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    # BLAS threads fight over 2 cores on tiny matrices (fusion p95 12.3 → 8.6 ms with one thread);
    # set before numpy loads. The caller's own setting wins.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser(argv).parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt as e:  # Ctrl-C: 130; a ProcessGroup's Stopped carries its signal (SIGTERM: 143)
        return 128 + int(getattr(e, "signum", signal.SIGINT))


if __name__ == "__main__":
    sys.exit(main())
