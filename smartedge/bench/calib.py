"""`smartedge bench calib`: online extrinsic calibration on the simulated 20-camera lab.

Framesets are built in-process from the simulated detector (edge_client.sim World "lab" +
TopDownPerception) and fed to the same CalibrationRun the server uses. Initial guess: the true
poses with every camera but the reference moved by `--init-m` in a random direction and rotated
by `--init-deg` about a random axis (per seed). Errors: after the rigid (no scale) alignment of the
estimated camera centres onto the true ones. The issue's full protocol is
`--duration 180 --seeds 10`; the default is shorter to fit a shared 2-core machine.
Last line JSON: {"sim": {pos_err_m, rot_err_deg, converge_s, cycle_s}, "sim_large_init":
{pos_err_m, rot_err_deg}, "shelf": null (not implemented yet)}.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from server.calibration.lie import so3_exp
from smartedge.bench.report import print_summary, print_table

if TYPE_CHECKING:  # the simulator and GTSAM load when a benchmark runs, not for `smartedge --help`
    from edge_client.perception.topdown import TopDownPerception
    from edge_client.sim import World
    from server.fusion.types import Frameset

RATE_HZ = 15.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", default=None, help="folder holding bonn_lab/ (default ../shared/data)")
    parser.add_argument("--duration", type=float, default=60.0, help="seconds of walking per run (issue: 180)")
    parser.add_argument("--seeds", type=int, default=1, help="seeds per scenario (issue: 10)")
    parser.add_argument("--persons", type=int, nargs="+", default=[2], help="person counts (issue: 1 2)")
    parser.add_argument("--init-m", type=float, default=0.25)
    parser.add_argument("--init-deg", type=float, default=10.0)
    parser.add_argument("--large-init", action="store_true", help="also run 0.50 m / 20° (2 persons)")
    parser.add_argument("--rate", type=float, default=RATE_HZ, help="frameset rate, Hz")


def perturb(T_true: Mapping[str, NDArray[np.float64]], reference: str, pos_m: float, rot_deg: float,
            rng: np.random.Generator) -> dict[str, NDArray[np.float64]]:
    """Every pose but the reference moved pos_m in a random direction, rotated rot_deg about a random axis."""
    out = {}
    for sid, T in T_true.items():
        Tp = np.array(T, dtype=np.float64, copy=True)
        if sid != reference:
            d, a = rng.normal(size=3), rng.normal(size=3)
            Tp[:3, 3] += pos_m * d / np.linalg.norm(d)
            Tp[:3, :3] = so3_exp(np.radians(rot_deg) * a / np.linalg.norm(a)) @ Tp[:3, :3]
        out[sid] = Tp
    return out


def sim_frameset(world: World, perception: TopDownPerception, camera_ids: Sequence[str], frame: int,
                 rate_hz: float) -> Frameset:
    """One frameset of every camera's simulated percepts at frame / rate_hz."""
    from api.messages import Percepts
    from edge_client.sources.base import SourceFrame
    from server.fusion.types import Frameset, View

    t = frame / rate_hz
    views = {}
    for sid in camera_ids:
        obs = world.observe(sid, t, frame)
        persons = perception.perceive(SourceFrame(frame_index=frame, capture_time_s=t, payload=obs.candidates), None)
        views[sid] = View(sid, Percepts(frame_index=frame, capture_time_s=t, persons=persons), t)
    return Frameset(frame, t, views)


def run_case(n_persons: int, seed: int, duration_s: float, pos_m: float, rot_deg: float, rate_hz: float,
             data_dir: Path | None) -> dict[str, float]:
    from edge_client.perception.topdown import TopDownPerception
    from edge_client.sim import World
    from server.calibration.config import CalibrationSettings
    from server.calibration.refine import rigid_alignment_errors
    from server.calibration.run import CalibrationRun

    world = World("lab", n_persons, seed, data_dir=data_dir)
    ids = sorted(world.cameras)
    T_true = {sid: world.cameras[sid].T_world_camera for sid in ids}
    T0 = perturb(T_true, ids[0], pos_m, rot_deg, np.random.default_rng([seed, 0xCA1]))
    run = CalibrationRun(0, {sid: world.cameras[sid].model for sid in ids}, T0,
                         CalibrationSettings(seed=seed), reference_camera=ids[0])
    perception = TopDownPerception()
    truth = np.stack([T_true[s] for s in run.engine.camera_ids])
    p0, r0 = rigid_alignment_errors(run.engine.T_world_camera, truth)
    t0 = time.perf_counter()
    for f in range(int(duration_s * rate_hz)):
        run.process(sim_frameset(world, perception, ids, f, rate_hz))
    e = run.engine
    pos, rot = rigid_alignment_errors(e.T_world_camera, truth)
    walls = [c.wall_s for c in e.cycles]
    return {"pos_err_m": float(pos.mean()), "rot_err_deg": float(rot.mean()), "pos_max_m": float(pos.max()),
            "init_pos_m": float(p0.mean()), "init_rot_deg": float(r0.mean()),
            "converge_s": float(e.converged_at_s) if e.converged_at_s is not None else float("nan"),
            "cycle_s": float(np.mean(walls)) if walls else float("nan"), "cycles": float(len(e.cycles)),
            "unconstrained": float(len(e.unconstrained())), "wall_s": time.perf_counter() - t0}


def _mean(rows: list[dict[str, float]], key: str) -> float | None:
    """Mean over the runs where the figure exists (None if none: e.g. never converged)."""
    vals = [r[key] for r in rows if np.isfinite(r[key])]
    return round(float(np.mean(vals)), 4) if vals else None


def _fmt(value: float | None, spec: str) -> str:
    return "—" if value is None else format(value, spec)


def main(args: argparse.Namespace) -> int:
    data = Path(args.data) if args.data else None
    cases = [(n, args.init_m, args.init_deg) for n in args.persons]
    if args.large_init:
        cases.append((2, 0.50, 20.0))
    results: dict[tuple[int, float, float], list[dict[str, float]]] = {}
    for n, pm, rd in cases:
        results[(n, pm, rd)] = [run_case(n, s, args.duration, pm, rd, args.rate, data) for s in range(args.seeds)]
    rows = []
    for (n, pm, rd), rs in results.items():
        rows.append((f"{n} person(s), init {pm:.2f} m / {rd:.0f}°",
                     f"pos {_fmt(_mean(rs, 'pos_err_m'), '.3f')} m "
                     f"(from {_fmt(_mean(rs, 'init_pos_m'), '.3f')}), "
                     f"rot {_fmt(_mean(rs, 'rot_err_deg'), '.2f')}° "
                     f"(from {_fmt(_mean(rs, 'init_rot_deg'), '.2f')}), "
                     f"converged {_fmt(_mean(rs, 'converge_s'), '.1f')} s, "
                     f"cycle {_fmt(_mean(rs, 'cycle_s'), '.3f')} s, "
                     f"{_fmt(_mean(rs, 'cycles'), '.0f')} cycles, "
                     f"{_fmt(_mean(rs, 'unconstrained'), '.1f')} unconstrained"))
    print_table(rows, f"calibration, simulated 20-camera lab, {args.duration:.0f} s × {args.seeds} seed(s) "
                      "(paper: 0.052 m / 0.44° at 0.25 m / 10°, 2 persons)")
    main_rs = results.get((2, args.init_m, args.init_deg)) or next(iter(results.values()))
    large = results.get((2, 0.50, 20.0))
    print_summary({
        "sim": {k: _mean(main_rs, k) for k in ("pos_err_m", "rot_err_deg", "converge_s", "cycle_s")},
        "sim_large_init": {k: _mean(large, k) for k in ("pos_err_m", "rot_err_deg")} if large else None,
        "shelf": None,
        "duration_s": args.duration, "seeds": args.seeds,
    })
    return 0
