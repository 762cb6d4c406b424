"""The Shelf PCP score, exactly per ../shared/data/shelf/README.md ("The PCP protocol").

1. Predictions: per Shelf frame a list of (track id, COCO-17 joints (17, 3), metres, NaN = missing),
   read from the JSON-lines output `{"frame", "persons": [{"id", "joints": [[x, y, z] | null] ×17}]}`.
2. COCO-17 → Shelf-14 with the README's head construction; a missing left/right shoulder, hip or ear
   takes its partner's position.
3. Ten parts: 8 limbs, head (bottom-head, top-head), torso (prediction's mid-hip = mean of its
   hips, to bottom-head; ground truth: its joint 14 and joint 12). A part is correct when the mean of
   its two endpoint errors is ≤ half the ground-truth part length.
4. Per actor and frame with ground truth: the predicted person with the smallest mean joint error
   (over the Shelf-14 joints it has); none → all ten parts wrong.
5. PCP (%) per actor 1–3 and their mean.

Beside PCP (a pass/fail per part at half its ground-truth length, blind to any change that stays
on one side of that line): `joint_error_mm`, the mean 3D error of the same matched persons' joints.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from api.joints import N_COCO, J

N_SHELF = 14
SHELF_MIDHIP = 14  # ground-truth joint 14
BOTTOM_HEAD, TOP_HEAD = 12, 13
# Shelf joints 0–11 take these COCO joints.
COCO_FOR_SHELF12 = (16, 14, 12, 11, 13, 15, 10, 8, 6, 5, 7, 9)
LIMB_PARTS = ((0, 1), (1, 2), (3, 4), (4, 5), (6, 7), (7, 8), (9, 10), (10, 11))
PARTS = (*LIMB_PARTS, (BOTTOM_HEAD, TOP_HEAD), (SHELF_MIDHIP, BOTTOM_HEAD))  # 10 parts, 15-joint indices
SCORED_ACTORS = (0, 1, 2)  # ground-truth ids 0–2 = actors 1–3
PARTNERS = ((J["l_shoulder"], J["r_shoulder"]), (J["l_hip"], J["r_hip"]), (J["l_ear"], J["r_ear"]))

Predictions = Mapping[int, Sequence[tuple[int, NDArray[np.float64]]]]
GroundTruth = Mapping[int, Mapping[int, NDArray[np.float64]]]


def load_ground_truth(path: str | Path, first_frame: int = 300) -> dict[int, dict[int, NDArray[np.float64]]]:
    """gt_dev_frames_300_450.txt → {Shelf frame: {actor id (0–3): joints (15, 3) metres}}.

    Format: header `15 <nframes>`; per frame a person count, then per person its id and a 4×15
    matrix (rows x, y, z, 1).
    """
    tok = np.array(Path(path).read_text().split(), dtype=np.float64)
    if tok.size < 2 or int(tok[0]) != 15:
        raise ValueError(f"{path}: header must be '15 <nframes>'")
    pos = 2
    out: dict[int, dict[int, NDArray[np.float64]]] = {}
    for f in range(int(tok[1])):
        n = int(tok[pos])
        pos += 1
        persons: dict[int, NDArray[np.float64]] = {}
        for _ in range(n):
            pid = int(tok[pos])
            m = tok[pos + 1: pos + 1 + 60]
            if m.size != 60:
                raise ValueError(f"{path}: truncated at frame {first_frame + f}")
            persons[pid] = m.reshape(4, 15)[:3].T.copy()
            pos += 61
        out[first_frame + f] = persons
    if pos != tok.size:
        raise ValueError(f"{path}: {tok.size - pos} numbers left over")
    return out


def fill_partners(joints17: ArrayLike) -> NDArray[np.float64]:
    """(…, 17, 3) with NaN → copy where a missing shoulder, hip or ear takes its partner's position."""
    x = np.array(joints17, dtype=np.float64)
    for a, b in PARTNERS:
        xa, xb = x[..., a, :].copy(), x[..., b, :].copy()
        x[..., a, :] = np.where(np.isnan(xa), xb, xa)
        x[..., b, :] = np.where(np.isnan(xb), xa, xb)
    return x


def coco17_to_shelf14(joints17: ArrayLike) -> NDArray[np.float64]:
    """COCO-17 joints (17, 3) (NaN = missing) → Shelf-14 (14, 3) with the README's head model."""
    x = fill_partners(joints17)
    out = np.empty((N_SHELF, 3))
    out[:12] = x[list(COCO_FOR_SHELF12)]
    nose = x[J["nose"]]
    mid_sho = 0.5 * (x[J["l_shoulder"]] + x[J["r_shoulder"]])
    hc = 0.5 * (x[J["l_ear"]] + x[J["r_ear"]])
    hb = 0.5 * (mid_sho + hc)
    ht = hb + 2.0 * (hc - hb)
    b = mid_sho
    t = b + (nose - b) * np.array([0.75, 0.75, 1.5])
    b = b + (nose - b) * 0.5
    out[TOP_HEAD] = 0.75 * t + 0.25 * ht
    out[BOTTOM_HEAD] = 0.75 * b + 0.25 * hb
    return out


def prediction_15(joints17: ArrayLike) -> NDArray[np.float64]:
    """Shelf-14 plus the prediction's mid-hip (mean of its hips, partner rule applied) → (15, 3)."""
    x = fill_partners(joints17)
    midhip = 0.5 * (x[J["l_hip"]] + x[J["r_hip"]])
    return np.concatenate([coco17_to_shelf14(joints17), midhip[None]], axis=0)


def parts_correct(pred15: NDArray[np.float64], gt15: NDArray[np.float64]) -> NDArray[np.bool_]:
    """(15, 3) prediction and ground truth → (10,) part correctness; NaN endpoints are wrong."""
    p = np.asarray(PARTS)
    err = np.linalg.norm(pred15 - gt15, axis=-1)  # (15,)
    length = np.linalg.norm(gt15[p[:, 0]] - gt15[p[:, 1]], axis=-1)
    mean_err = 0.5 * (err[p[:, 0]] + err[p[:, 1]])
    with np.errstate(invalid="ignore"):
        return np.nan_to_num(mean_err, nan=np.inf) <= 0.5 * length


def mean_joint_error(pred15: NDArray[np.float64], gt15: NDArray[np.float64]) -> float:
    """Mean Euclidean error (m) over the Shelf-14 joints the prediction has (inf if none)."""
    err = np.linalg.norm(pred15[:N_SHELF] - gt15[:N_SHELF], axis=-1)
    ok = np.isfinite(err)
    return float(err[ok].mean()) if ok.any() else float("inf")


def matched_prediction(
    persons: Sequence[tuple[int, NDArray[np.float64]]], gt15: NDArray[np.float64]
) -> NDArray[np.float64] | None:
    """The prediction (15, 3) (`prediction_15`) with the smallest mean joint error to gt15, or None
    when there is no person or none has a joint (step 4 of the protocol)."""
    preds = [prediction_15(j) for _, j in persons]
    if not preds:
        return None
    errs = [mean_joint_error(p, gt15) for p in preds]
    k = int(np.argmin(errs))
    return preds[k] if np.isfinite(errs[k]) else None


def pcp(
    predictions: Predictions, gt: GroundTruth, actors: Iterable[int] = SCORED_ACTORS
) -> dict[str, float | None]:
    """PCP (%) per actor ("actor1" … for ids 0 …) and "avg" (mean over actors with ground truth).

    predictions: {frame: [(id, joints (17, 3)), …]}; gt: {frame: {actor id: (15, 3)}}. Only frames
    in gt count; a frame missing from predictions counts as no person. None for an actor without
    ground truth (and for avg when no actor has any).
    """
    out: dict[str, float | None] = {}
    for a in actors:
        correct = total = 0
        for frame, persons in gt.items():
            if a not in persons:
                continue
            g = persons[a]
            total += len(PARTS)
            best = matched_prediction(predictions.get(frame, ()), g)
            if best is not None:
                correct += int(parts_correct(best, g).sum())
        out[f"actor{a + 1}"] = 100.0 * correct / total if total else None
    vals = [v for v in out.values() if v is not None]
    out["avg"] = float(np.mean(vals)) if vals else None
    return out


def joint_error_mm(
    predictions: Predictions, gt: GroundTruth, actors: Iterable[int] = SCORED_ACTORS
) -> dict[str, float | int | None]:
    """Mean 3D error (mm) of the Shelf-14 joints of each actor's matched prediction (as `pcp`
    selects it), per actor ("actor1" …) and over all their joints ("all"); "missing": joints
    without a prediction (no person, or a joint the person lacks), left out of the means. None for
    an actor without any predicted joint.
    """
    out: dict[str, float | int | None] = {}
    every: list[NDArray[np.float64]] = []
    missing = 0
    for a in actors:
        errs: list[NDArray[np.float64]] = []
        for frame, persons in gt.items():
            if a not in persons:
                continue
            g = persons[a]
            best = matched_prediction(predictions.get(frame, ()), g)
            e = np.full(N_SHELF, np.nan) if best is None else np.linalg.norm(best[:N_SHELF] - g[:N_SHELF], axis=-1)
            missing += int(np.isnan(e).sum())
            errs.append(e[np.isfinite(e)])
        got = np.concatenate(errs) if errs else np.zeros(0)
        out[f"actor{a + 1}"] = 1e3 * float(got.mean()) if got.size else None
        every.append(got)
    got = np.concatenate(every) if every else np.zeros(0)
    out["all"] = 1e3 * float(got.mean()) if got.size else None
    out["missing"] = missing
    return out


def read_poses_jsonl(path: str | Path) -> dict[int, list[tuple[int, NDArray[np.float64]]]]:
    """Read the benchmark's JSON-lines output → {frame: [(id, joints (17, 3) with NaN), …]}.

    A frame appearing on several lines keeps the last line (one frameset per frame).
    """
    out: dict[int, list[tuple[int, NDArray[np.float64]]]] = {}
    for line in Path(path).read_text().splitlines():
        if not line.strip():
            continue
        rec = json.loads(line)
        persons = []
        for p in rec["persons"]:
            joints = p["joints"]
            if len(joints) != N_COCO:
                raise ValueError(f"frame {rec['frame']}: person {p['id']} has {len(joints)} joints, not 17")
            arr = np.array([[np.nan] * 3 if j is None else j for j in joints], dtype=np.float64)
            persons.append((int(p["id"]), arr))
        out[int(rec["frame"])] = persons
    return out


def pose_line(frame: int, persons: Iterable[tuple[int, ArrayLike]]) -> str:
    """One output line: persons as (id, joints (17, 3) metres, NaN = missing) → JSON text."""
    items = []
    for pid, joints in persons:
        j = np.asarray(joints, dtype=np.float64).reshape(N_COCO, 3)
        rows = [[round(float(v), 5) for v in r] if np.all(np.isfinite(r)) else None for r in j]
        items.append({"id": int(pid), "joints": rows})
    return json.dumps({"frame": int(frame), "persons": items}, separators=(",", ":"))
