"""models/verify.py: the check of rebuilt ONNX files against the committed ones."""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import pytest

MODELS = Path(__file__).resolve().parents[3] / "models"
_spec = importlib.util.spec_from_file_location("models_verify", MODELS / "verify.py")
assert _spec is not None and _spec.loader is not None
verify = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(verify)


def test_committed_models_match_their_checksums() -> None:
    sums = verify.read_sums(MODELS / "SHA256SUMS")
    assert set(sums) == {"blazepose-lite.onnx", "blazepose-detector.onnx"}
    for name, digest in sums.items():
        assert verify.sha256(MODELS / name) == digest


def test_a_copy_passes_and_a_different_model_fails(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lite, det = MODELS / "blazepose-lite.onnx", MODELS / "blazepose-detector.onnx"
    assert verify.compare(lite, lite, 1e-4, 1e-4) == (True, "identical bytes")
    ok, summary = verify.compare(det, lite, 1e-4, 1e-4)
    assert not ok and "different inputs/outputs" in summary
    # A rebuilt folder where the detector stands in for the landmark model fails as a whole.
    shutil.copy(det, tmp_path / "blazepose-detector.onnx")
    shutil.copy(det, tmp_path / "blazepose-lite.onnx")
    assert verify.main([str(tmp_path)]) == 1
    assert "FAIL" in capsys.readouterr().out
    (tmp_path / "blazepose-lite.onnx").unlink()
    assert verify.main([str(tmp_path)]) == 2


def test_fixed_inputs_stay_in_the_model_input_range() -> None:
    s = verify.session(MODELS / "blazepose-detector.onnx")
    feeds = verify.fixed_inputs(s)
    assert len(feeds) == 2
    for feed in feeds:
        x = feed["input"]
        assert x.shape == (verify.BATCH, 224, 224, 3) and -1.0 <= x.min() < x.max() <= 1.0


def test_other_bytes_same_numbers_pass_on_the_numbers(tmp_path: Path) -> None:
    # Appending a ModelProto doc_string field (number 6, length-delimited) changes the bytes, not
    # the model: the comparison must fall through to the numbers and find them equal.
    det = MODELS / "blazepose-detector.onnx"
    note = b"rebuilt"
    (tmp_path / det.name).write_bytes(det.read_bytes() + bytes([6 << 3 | 2, len(note)]) + note)
    ok, summary = verify.compare(tmp_path / det.name, det, 1e-4, 1e-4)
    assert ok and summary.startswith("numerically equal") and "max |Δ| 0," in summary
