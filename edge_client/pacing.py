"""Which due frame the sensor perceives: newest wins, except to catch up after a short stall.

A sensor perceives frames as they come. When it falls behind (its last perception overran, or the
machine stalled it), perceiving every late frame would let latency build up, so the newest frame due
wins and the ones it supersedes are dropped. A stall of the whole machine, though, delays every sensor
at once: newest-wins then drops the same frames on every sensor and the backend never fuses them (on
`bench shelf` three of 301 framesets went missing that way, each a frame without any person). So a
late frame is still perceived when catching up is cheap: perception has room (its recent median
wall time per frame under half a period, so the backlog clears within a few frames) and the frame
is at most `catch_up_s` old. Wall time, not CPU time: a perception waiting on an accelerator spends
little CPU yet has no room; the median, so that the stall itself does not count as perception time.
"""

from __future__ import annotations

ROOM_FRACTION = 0.5  # perception's median wall time per frame under this fraction of a period: it has room


def drop_late_frame(lag_s: float, period_s: float, perceive_s: float, catch_up_s: float) -> bool:
    """True when a frame `lag_s` past its capture time gives way to a newer one.

    period_s: the source's frame period; perceive_s: perception's recent median wall time per frame.
    A frame whose successor is not yet due is always perceived.
    """
    if lag_s < period_s:
        return False
    has_room = perceive_s < ROOM_FRACTION * period_s
    return not (has_room and lag_s <= catch_up_s)
