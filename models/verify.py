"""Check rebuilt ONNX models against the committed ones: same bytes, or the same model in numbers.

Usage: python models/verify.py REBUILT_DIR [--reference DIR] [--atol A] [--rtol R]

For every model listed in the reference folder's SHA256SUMS (default: this folder), the rebuilt
file of the same name must either have the same SHA256, or else:
- the same inputs and outputs (names, element types, shapes; a free batch dimension counts as
  equal whatever its symbolic name), and
- numerically equal outputs on fixed inputs (a seeded uniform batch in the model's input range and a
  smooth gradient image): |rebuilt − reference| ≤ atol + rtol·|reference| for every output value.

tf2onnx's conversion is not bit-reproducible (generated constant names depend on the run), so the
numbers are the check that matters; the bytes only decide whether it is needed. Needs numpy and
onnxruntime (the project's runtime venv has both). Exit status 0 when every model passes, 1 when
one fails, 2 when a file is missing.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
from numpy.typing import NDArray

HERE = Path(__file__).resolve().parent
# Input value range per model input name (models/README.md): the detector takes RGB in [−1, 1],
# the landmark model RGB in [0, 1].
INPUT_RANGE = {"input": (-1.0, 1.0), "input_1": (0.0, 1.0)}
BATCH = 2
SEED = 20240


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_sums(path: Path) -> dict[str, str]:
    """SHA256SUMS (`sha256sum` format) → {file name: hex digest}."""
    out = {}
    for line in path.read_text().splitlines():
        if line.strip():
            digest, name = line.split(maxsplit=1)
            out[name.lstrip("*").strip()] = digest
    return out


def session(path: Path) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.log_severity_level = 3
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


def signature(s: ort.InferenceSession) -> tuple[list[tuple[str, str, tuple[object, ...]]], ...]:
    """(inputs, outputs) as (name, type, shape) with symbolic dimensions written as None."""
    def one(args: list[ort.NodeArg]) -> list[tuple[str, str, tuple[object, ...]]]:
        return [(a.name, a.type, tuple(d if isinstance(d, int) else None for d in a.shape)) for a in args]
    return one(s.get_inputs()), one(s.get_outputs())


def fixed_inputs(s: ort.InferenceSession) -> list[dict[str, NDArray[np.float32]]]:
    """Two input feeds per model: seeded uniform noise and a smooth gradient, in the input's range."""
    rng = np.random.default_rng(SEED)
    feeds: list[dict[str, NDArray[np.float32]]] = [{}, {}]
    for a in s.get_inputs():
        shape = [BATCH if not isinstance(d, int) else d for d in a.shape]
        lo, hi = INPUT_RANGE.get(a.name, (0.0, 1.0))
        feeds[0][a.name] = rng.uniform(lo, hi, shape).astype(np.float32)
        h, w = shape[1], shape[2]
        yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
        ramp = np.stack([xx, yy, 0.5 * (1 + np.sin(6 * np.pi * xx * yy))], axis=-1)[..., : shape[3]]
        feeds[1][a.name] = np.broadcast_to(lo + (hi - lo) * ramp, shape).astype(np.float32)
    return feeds


def compare(rebuilt: Path, reference: Path, atol: float, rtol: float) -> tuple[bool, str]:
    """(passed, one-line summary) for one pair of model files."""
    if sha256(rebuilt) == sha256(reference):
        return True, "identical bytes"
    a, b = session(rebuilt), session(reference)
    if signature(a) != signature(b):
        return False, f"different inputs/outputs: {signature(a)} vs {signature(b)}"
    names = [o.name for o in b.get_outputs()]
    worst_abs, worst_rel, ok = 0.0, 0.0, True
    for feed in fixed_inputs(b):
        for name, x, y in zip(names, a.run(names, feed), b.run(names, feed), strict=True):
            x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
            if x.shape != y.shape or not (np.isfinite(x) == np.isfinite(y)).all():
                return False, f"output {name}: shape {x.shape} vs {y.shape} or non-finite values differ"
            d = np.abs(x - y)[np.isfinite(y)]
            ref = np.abs(y)[np.isfinite(y)]
            worst_abs = max(worst_abs, float(d.max(initial=0.0)))
            worst_rel = max(worst_rel, float((d / np.maximum(ref, 1e-12)).max(initial=0.0)))
            ok &= bool(np.all(d <= atol + rtol * ref))
    verdict = "numerically equal" if ok else "OUTPUTS DIFFER"
    return ok, (f"{verdict} (bytes differ; same inputs/outputs; {len(names)} outputs on "
                f"{2 * BATCH} fixed inputs: max |Δ| {worst_abs:.3g}, max relative {worst_rel:.3g}; "
                f"tolerance {atol:g} + {rtol:g}·|ref|)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                epilog="Run by models/build.sh after a rebuild; also usable by hand.")
    p.add_argument("rebuilt", type=Path, help="folder with the rebuilt .onnx files")
    p.add_argument("--reference", type=Path, default=HERE,
                   help="folder with the committed models and SHA256SUMS (default: models/)")
    p.add_argument("--atol", type=float, default=1e-4, help="absolute tolerance (default 1e-4)")
    p.add_argument("--rtol", type=float, default=1e-4, help="relative tolerance (default 1e-4)")
    args = p.parse_args(argv)
    sums = read_sums(args.reference / "SHA256SUMS")
    status = 0
    for name, digest in sums.items():
        ref, new = args.reference / name, args.rebuilt / name
        for f in (ref, new):
            if not f.is_file():
                print(f"{name}: missing {f}", file=sys.stderr)
                return 2
        if sha256(ref) != digest:
            print(f"{name}: the reference file does not match SHA256SUMS", file=sys.stderr)
            return 2
        ok, summary = compare(new, ref, args.atol, args.rtol)
        print(f"{name}: {'ok' if ok else 'FAIL'} — {summary}")
        status |= 0 if ok else 1
    return status


if __name__ == "__main__":
    sys.exit(main())
