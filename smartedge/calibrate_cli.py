"""`smartedge calibrate --server URL`: run an online calibration on the live streams, with a
progress bar, and apply the result (or not, with --no-apply).

Admin token from --token or SMARTEDGE_ADMIN_TOKEN. Exit codes: 0 applied (or finished with
--no-apply), 1 the run failed or left cameras unconstrained without --allow-unconstrained, 2 bad
arguments / server refused.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

import httpx

API = "/api/v1"
POLL_S = 0.5
# stop and apply wait for the run's final bundle adjustment (the server gives it up to 900 s)
FINISH_TIMEOUT_S = 960.0
TERMINAL = {"converged", "finished", "stopped", "failed", "applied"}


def add_calibrate_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--server", required=True, help="backend base URL, e.g. http://127.0.0.1:8000")
    parser.add_argument("--token", default=None, help="admin token (default $SMARTEDGE_ADMIN_TOKEN)")
    parser.add_argument("--duration", type=float, default=120.0, help="seconds of capture time (default 120)")
    parser.add_argument("--auto-stop", action="store_true",
                        help="stop early once two consecutive bundle solves agree (first checked at 80 s of "
                             "watched time, then every 20 s; each solve pauses the run for tens of seconds, "
                             "which count toward --duration: give e.g. 300)")
    parser.add_argument("--height-min", type=float, default=1.70, help="expected person height, lower end, m")
    parser.add_argument("--height-max", type=float, default=2.00, help="upper end, m")
    parser.add_argument("--reference", default=None, help="camera kept fixed (default: the one seeing most people)")
    parser.add_argument("--initial", default=None,
                        help="JSON file {sensor_id: 4×4 T_world_camera} as the initial guess "
                             "(default the active calibration)")
    parser.add_argument("--no-apply", action="store_true", help="only report the result")
    parser.add_argument("--allow-unconstrained", action="store_true",
                        help="apply even if some cameras could not be calibrated (they keep their pose)")
    parser.add_argument("--timeout", type=float, default=None, help="give up after S wall seconds")


def _bar(state: dict[str, Any], duration_s: float, width: int = 30) -> str:
    frac = min(state["elapsed_s"] / duration_s, 1.0) if duration_s > 0 else 0.0
    filled = int(round(frac * width))
    rp = state.get("reprojection_px")
    return (f"\r[{'#' * filled}{'.' * (width - filled)}] {state['elapsed_s']:6.1f}/{duration_s:.0f} s  "
            f"cycles {state['cycles']:4d}  hyps {state['hypotheses_used']:6d}  "
            f"reproj {rp if rp is None else f'{rp:.2f}'} px  {state['status']:<9}")


def run_calibrate(args: argparse.Namespace) -> int:
    token = args.token or os.environ.get("SMARTEDGE_ADMIN_TOKEN")
    if not token:
        print("an admin token is needed (--token or SMARTEDGE_ADMIN_TOKEN)", file=sys.stderr)
        return 2
    body: dict[str, Any] = {"duration_s": args.duration, "auto_stop": args.auto_stop,
                            "height_min_m": args.height_min, "height_max_m": args.height_max,
                            "reference_camera": args.reference}
    if args.initial:
        with open(args.initial) as f:
            body["initial_extrinsics"] = {sid: {"T_world_camera": T} for sid, T in json.load(f).items()}
    headers = {"Authorization": f"Bearer {token}"}
    deadline = time.monotonic() + args.timeout if args.timeout else None
    with httpx.Client(base_url=args.server.rstrip("/") + API, headers=headers, timeout=30.0) as client:
        r = client.post("/calibration/runs", json=body)
        if r.status_code != 201:
            print(f"server refused the run ({r.status_code}): {r.text}", file=sys.stderr)
            return 2
        state = r.json()
        run_id = state["run_id"]
        while state["status"] not in TERMINAL:
            if deadline is not None and time.monotonic() > deadline:
                print("\nstopping: the final bundle adjustment can take minutes …", file=sys.stderr, flush=True)
                state = client.post(f"/calibration/runs/{run_id}/stop", timeout=FINISH_TIMEOUT_S).json()
                break
            time.sleep(POLL_S)
            state = client.get(f"/calibration/runs/{run_id}").json()
            print(_bar(state, args.duration), end="", flush=True)
        print()
        for cam in state["cameras"]:
            solved = cam.get("solve_observations")
            print(f"  {cam['sensor_id']:<12} σ {cam['sigma_position_m']:.3f} m / {cam['sigma_rotation_deg']:.2f}°  "
                  f"{cam['observations']:6d} obs"
                  + (f" ({solved:6d} in the joint solve)" if solved is not None else "")
                  + f"  {cam['reason'] or 'ok'}"
                  + (f"  (placed by resection {cam['resections']}×)" if cam.get("resections") else ""))
        if state["status"] == "failed":
            print(f"run failed: {state['error']}", file=sys.stderr)
            return 1
        if state["unconstrained"] and not args.allow_unconstrained:
            print("not applied: unconstrained cameras " + ", ".join(state["unconstrained"]), file=sys.stderr)
            return 1
        if args.no_apply:
            return 0
        r = client.post(f"/calibration/runs/{run_id}/apply", timeout=FINISH_TIMEOUT_S)
        if r.status_code != 200:
            print(f"apply refused ({r.status_code}): {r.text}", file=sys.stderr)
            return 1
        print(f"applied as calibration version {r.json()['version']}")
    return 0
