"""The note an applied run's calibration version carries."""

from __future__ import annotations

from api.rest import CalibrationRunState
from server.routes.calibration_runs import NOTE_ERROR_CHARS, version_note


def _state(error: str | None) -> CalibrationRunState:
    return CalibrationRunState(run_id=7, status="stopped", reference_camera="cam_0", elapsed_s=60.0,
                               framesets_seen=600, framesets_used=500, hypotheses_total=900,
                               hypotheses_queued=40, hypotheses_used=4000, cycles=110, converged=False,
                               cameras=[], error=error)


def test_the_note_names_the_run_and_the_cameras_it_left_alone() -> None:
    note = version_note(_state(None), {"cam_9": "no person seen", "cam_2": "disconnected"})
    assert note == "run 7: 110 cycles, 4000 hypotheses; unchanged (unconstrained): cam_2, cam_9"


def test_the_note_carries_the_first_line_of_the_runs_error_cut_short() -> None:
    gtsam = ("Indeterminant linear system detected while working near variable 3 (Symbol: x3). "
             + "x" * 400 + "\nThresholds and the rest of the message\n")
    note = version_note(_state(gtsam), {})
    assert note.startswith("run 7: 110 cycles, 4000 hypotheses; Indeterminant linear system detected")
    assert "\n" not in note and "Thresholds" not in note
    assert note.endswith("…") and len(note) == len("run 7: 110 cycles, 4000 hypotheses; ") + NOTE_ERROR_CHARS + 1
    short = "the final bundle adjustment did not end within 900 s, the online estimate stands"
    assert version_note(_state(short), {}).endswith("; " + short)
