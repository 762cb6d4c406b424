"""`smartedge calibrate --server URL`: run an online calibration on the live streams, with a
progress bar, and apply the result (or not, with --no-apply).

Admin token from --token or SMARTEDGE_ADMIN_TOKEN (a server without one set generates it into
<data-dir>/admin_token). Exit codes: 0 applied (or finished with --no-apply), 1 the run failed, left
cameras unconstrained without --allow-unconstrained, was stopped by --timeout or went missing, 2 bad
arguments / server unreachable or refused, 130 interrupted (the run is asked to stop, nothing applied).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

import httpx
import numpy as np

from server.calibration.lie import angle_deg

API = "/api/v1"
POLL_S = 0.5
# Without a terminal (a log file, a pipe), a progress line at most this often (and on every change of activity).
PLAIN_EVERY_S = 10.0
# stop and apply wait for the run's final bundle adjustment (the server gives it up to 900 s)
FINISH_TIMEOUT_S = 960.0
TERMINAL = {"converged", "finished", "stopped", "failed", "applied"}


def add_calibrate_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--server", required=True, metavar="URL", help="backend base URL, e.g. http://127.0.0.1:8000")
    parser.add_argument("--token", default=None, metavar="T",
                        help="admin token (default $SMARTEDGE_ADMIN_TOKEN; a server started without one wrote "
                             "it to <data-dir>/admin_token)")
    parser.add_argument("--duration", type=float, default=120.0, metavar="S",
                        help="seconds of capture time (default 120)")
    parser.add_argument("--auto-stop", action="store_true",
                        help="stop early once two consecutive bundle solves agree (first checked at 80 s of "
                             "watched time, then every 20 s; each solve pauses the run for tens of seconds, "
                             "which count toward --duration: give e.g. 300)")
    parser.add_argument("--height-min", type=float, default=1.70, metavar="M",
                        help="expected person height, lower end, m (default 1.70)")
    parser.add_argument("--height-max", type=float, default=2.00, metavar="M", help="upper end, m (default 2.00)")
    parser.add_argument("--reference", default=None, metavar="ID",
                        help="camera kept fixed (default: the one seeing most people)")
    parser.add_argument("--initial", default=None, metavar="FILE",
                        help="JSON file {sensor_id: 4×4 T_world_camera} (or a saved GET /api/v1/cameras list) "
                             "as the initial guess (default the active calibration; a camera without any pose "
                             "yet needs one here)")
    parser.add_argument("--no-apply", action="store_true", help="only report the result")
    parser.add_argument("--allow-unconstrained", action="store_true",
                        help="apply even if some cameras could not be calibrated (they keep their pose)")
    parser.add_argument("--timeout", type=float, default=None, metavar="S",
                        help="stop the run after S wall seconds and report it without applying")


class CliError(Exception):
    """A failure to report in one line, with the exit code."""

    def __init__(self, message: str, code: int) -> None:
        super().__init__(message)
        self.code = code


def _call(client: httpx.Client, method: str, path: str, expect: int, what: str, code: int = 1,
          **kw: Any) -> Any:
    """The JSON body of a request that must answer `expect`; CliError otherwise: exit code 2 when the server
    cannot be reached or refuses the token, else `code`, with the server's detail."""
    try:
        r = client.request(method, path, **kw)
    except httpx.TimeoutException:
        raise CliError(f"{what}: no answer from the server at {client.base_url} in time", 1) from None
    except httpx.HTTPError as e:
        raise CliError(f"{what}: cannot reach the server at {client.base_url}: {e}", 2) from None
    if r.status_code != expect:
        try:
            body = r.json()
        except ValueError:
            body = None
        detail = body["detail"] if isinstance(body, dict) and "detail" in body else r.text
        raise CliError(f"{what} ({r.status_code}): {_readable(detail)}", 2 if r.status_code in (401, 403) else code)
    return r.json()


def _readable(detail: Any) -> str:
    """A server's error detail in one line: a request validation's list of errors as "field: message; …"."""
    if not isinstance(detail, list):
        return str(detail)
    parts = []
    for err in detail:
        if not isinstance(err, dict):
            parts.append(str(err))
            continue
        loc = [str(x) for x in err.get("loc", []) if x != "body"]
        parts.append(f"{'.'.join(loc)}: {err.get('msg', err)}" if loc else str(err.get("msg", err)))
    return "; ".join(parts)


def _extrinsics_by_sensor(cameras: list[dict[str, Any]]) -> dict[str, Any]:
    """A GET /cameras list as {sensor_id: extrinsics} for the cameras that have a pose."""
    return {c["sensor_id"]: c["extrinsics"] for c in cameras if c.get("extrinsics")}


def _load_initial(path: str) -> dict[str, Any]:
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except OSError as e:
        raise CliError(f"--initial: cannot read {path}: {e.strerror}", 2) from None
    except ValueError as e:
        raise CliError(f"--initial: {path} is not JSON: {e}", 2) from None
    if isinstance(doc, list):  # GET /cameras as saved: [{"sensor_id", "extrinsics": {"T_world_camera"}}, …]
        try:
            doc = _extrinsics_by_sensor(doc)
        except (TypeError, KeyError, AttributeError):
            doc = None
    if not isinstance(doc, dict):
        raise CliError(f"--initial: {path} must map sensor ids to 4×4 T_world_camera matrices "
                       "(or be a saved GET /cameras list)", 2)
    return {sid: T if isinstance(T, dict) else {"T_world_camera": T} for sid, T in doc.items()}


def _activity(state: dict[str, Any]) -> str:
    """What the run is doing: its status, or the bundle adjustment it has been in for a while (elapsed_s and
    cycles stand still meanwhile)."""
    solving = state.get("solving_s")
    return state["status"] if solving is None else f"bundle adjustment {solving:.0f} s"


def _bar(state: dict[str, Any], duration_s: float, width: int = 30) -> str:
    frac = min(state["elapsed_s"] / duration_s, 1.0) if duration_s > 0 else 0.0
    filled = int(round(frac * width))
    rp = state.get("reprojection_px")
    return (f"[{'#' * filled}{'.' * (width - filled)}] {state['elapsed_s']:6.1f}/{duration_s:.0f} s  "
            f"hyps {state['hypotheses_total']:5d}  cycles {state['cycles']:4d}  "
            f"reproj {'—' if rp is None else f'{rp:.2f}'} px  {_activity(state):<22}")


class _Progress:
    """The run's progress on stdout: on a terminal one bar redrawn in place; elsewhere (a log file, a pipe)
    a line every PLAIN_EVERY_S and whenever what the run is doing changes."""

    def __init__(self, duration_s: float) -> None:
        self.duration_s = duration_s
        self.tty = sys.stdout.isatty()
        self._drawn = False
        self._printed_at = -float("inf")
        self._doing: tuple[str, bool] | None = None

    def show(self, state: dict[str, Any]) -> None:
        line = _bar(state, self.duration_s)
        if self.tty:
            print("\r" + line, end="", flush=True)
            self._drawn = True
            return
        doing = (state["status"], state.get("solving_s") is not None)
        now = time.monotonic()
        if doing != self._doing or now - self._printed_at >= PLAIN_EVERY_S:
            print(line.rstrip(), flush=True)
            self._doing, self._printed_at = doing, now

    def end(self) -> None:
        """End the bar's line (on a terminal), before anything else is printed."""
        if self._drawn:
            print()
            self._drawn = False


EPILOG = ("exit codes: 0 applied (or finished, with --no-apply); 1 the run failed, left cameras unconstrained "
          "(without --allow-unconstrained), was stopped by --timeout, or went missing; 2 bad arguments, or the "
          "server unreachable or refusing; 130 interrupted")


def run_calibrate(args: argparse.Namespace) -> int:
    try:
        return _calibrate(args)
    except CliError as e:
        print(e, file=sys.stderr)
        return e.code
    except KeyboardInterrupt:  # outside the progress loop (which stops the run): starting, or applying
        print("\ninterrupted", file=sys.stderr)
        return 130


def _calibrate(args: argparse.Namespace) -> int:
    token = args.token or os.environ.get("SMARTEDGE_ADMIN_TOKEN")
    if not token:
        raise CliError("an admin token is needed (--token or SMARTEDGE_ADMIN_TOKEN; a server started without "
                       "one wrote it to <data-dir>/admin_token)", 2)
    body: dict[str, Any] = {"duration_s": args.duration, "auto_stop": args.auto_stop,
                            "height_min_m": args.height_min, "height_max_m": args.height_max,
                            "reference_camera": args.reference}
    if args.initial:
        body["initial_extrinsics"] = _load_initial(args.initial)
    headers = {"Authorization": f"Bearer {token}"}
    deadline = time.monotonic() + args.timeout if args.timeout is not None else None
    progress = _Progress(args.duration)
    with httpx.Client(base_url=args.server.rstrip("/") + API, headers=headers, timeout=30.0) as client:
        # the poses the run starts from, to show how far each camera moved
        initial = _extrinsics_by_sensor(_call(client, "GET", "/cameras", 200, "listing the cameras", code=2))
        initial.update(body.get("initial_extrinsics") or {})
        state = _call(client, "POST", "/calibration/runs", 201, "server refused the run", code=2, json=body)
        run_id = state["run_id"]
        timed_out = False
        try:
            while state["status"] not in TERMINAL:
                if deadline is not None and time.monotonic() > deadline:
                    progress.end()
                    print("--timeout: stopping; the final bundle adjustment can take minutes …",
                          file=sys.stderr, flush=True)
                    state = _call(client, "POST", f"/calibration/runs/{run_id}/stop", 200, f"stopping run {run_id}",
                                  timeout=FINISH_TIMEOUT_S)
                    timed_out = True
                    break
                time.sleep(POLL_S)
                try:
                    state = _call(client, "GET", f"/calibration/runs/{run_id}", 200,
                                  f"run {run_id} is no longer on the server (restarted?)")
                except CliError:
                    progress.end()
                    raise
                progress.show(state)
        except KeyboardInterrupt:
            progress.end()
            print(f"interrupted: asking the server to stop run {run_id}; nothing applied", file=sys.stderr)
            try:
                client.post(f"/calibration/runs/{run_id}/stop", timeout=5.0)
            except httpx.HTTPError:
                pass  # the stop request may outlast the wait: the server finishes it on its own
            return 130
        progress.show(state)  # the end state (the stop's answer, or a run that ended at once) if not yet shown
        progress.end()
        _print_cameras(state, initial)
        if state.get("error"):
            print(f"run {state['status']}: {state['error']}", file=sys.stderr)
        if state["status"] == "failed":
            return 1
        if timed_out:
            print(f"not applied: stopped by --timeout; the server keeps run {run_id} and its result "
                  f"(POST {API}/calibration/runs/{run_id}/apply stores it)", file=sys.stderr)
            return 1
        if state["unconstrained"] and not args.allow_unconstrained:
            print("not applied: unconstrained cameras " + ", ".join(state["unconstrained"]), file=sys.stderr)
            return 1
        if args.no_apply:
            print(f"not applied (--no-apply): the server keeps run {run_id} and its result "
                  f"(POST {API}/calibration/runs/{run_id}/apply stores it)")
            return 0
        applied = _call(client, "POST", f"/calibration/runs/{run_id}/apply", 200, "apply refused",
                        timeout=FINISH_TIMEOUT_S)
        print(f"applied as calibration version {applied['version']}")
    return 0


def _moved(initial: dict[str, Any] | None, final: dict[str, Any]) -> str:
    """How far a camera's estimate is from the pose the run started it at (position m / rotation °)."""
    if initial is None:
        return ""
    T0, T1 = np.asarray(initial["T_world_camera"], float), np.asarray(final["T_world_camera"], float)
    if T0.shape != (4, 4) or T1.shape != (4, 4):
        return ""
    turned_deg = float(angle_deg(T1[:3, :3] @ T0[:3, :3].T))
    return f"moved {np.linalg.norm(T1[:3, 3] - T0[:3, 3]):.3f} m / {turned_deg:5.2f}°  "


def _print_cameras(state: dict[str, Any], initial: dict[str, Any]) -> None:
    for cam in state["cameras"]:
        solved = cam.get("solve_observations")
        covered = cam.get("image_coverage")
        print(f"  {cam['sensor_id']:<12} {_moved(initial.get(cam['sensor_id']), cam['extrinsics'])}"
              f"σ {cam['sigma_position_m']:.3f} m / {cam['sigma_rotation_deg']:.2f}°  "
              f"{cam['observations']:6d} obs"
              + (f" ({solved:6d} in the joint solve)" if solved is not None else "")
              + (f"  image {covered:4.0%}" if covered is not None else "")
              + f"  {cam['reason'] or 'ok'}"
              + (f"  (placed by resection {cam['resections']}×)" if cam.get("resections") else "")
              + (f"\n{'':<15}{cam['advice']}" if cam.get("advice") else ""))
