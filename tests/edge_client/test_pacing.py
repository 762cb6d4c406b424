"""edge_client.pacing: newest wins, except to catch up after a short stall."""

from __future__ import annotations

import pytest

from edge_client.pacing import drop_late_frame

PERIOD_S = 0.04  # 25 Hz


@pytest.mark.parametrize(("lag_s", "perceive_s", "catch_up_s", "dropped"), [
    (0.039, 1.0, 0.0, False),  # its successor is not due yet: always perceived, even without room
    (0.10, 0.005, 0.2, False),  # late, perception has room, within the budget: caught up
    (0.20, 0.005, 0.2, False),  # at the budget
    (0.21, 0.005, 0.2, True),  # beyond it
    (0.10, 0.021, 0.2, True),  # perception takes over half a period: no room, newest wins
    (0.05, 0.005, 0.0, True),  # catch_up_s 0: newest always wins
])
def test_drop_late_frame(lag_s: float, perceive_s: float, catch_up_s: float, dropped: bool) -> None:
    assert drop_late_frame(lag_s, PERIOD_S, perceive_s, catch_up_s) is dropped
