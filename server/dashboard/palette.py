"""Colours of the 3D view: sensor status colours and a stable per-track palette (RGB, 0-255)."""

from __future__ import annotations

from typing import Final, Literal, get_args

Rgb = tuple[int, int, int]

SensorStatus = Literal["live", "stale", "error", "offline"]
SENSOR_STATUSES: Final[tuple[str, ...]] = get_args(SensorStatus)

STATUS_RGB: Final[dict[str, Rgb]] = {
    "live": (40, 170, 70),
    "stale": (230, 160, 20),
    "error": (210, 40, 40),
    "offline": (130, 130, 130),
}

# Matplotlib's tab10 (Vega category10): distinct, readable on the light viser background.
# Track ids are assigned by the tracker, so id % 10 keeps a person's colour for its whole life.
TRACK_PALETTE: Final[tuple[Rgb, ...]] = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
)


def track_rgb(track_id: int) -> Rgb:
    return TRACK_PALETTE[track_id % len(TRACK_PALETTE)]


def status_rgb(status: str) -> Rgb:
    """Colour of a sensor status; raises ValueError naming an unknown status."""
    try:
        return STATUS_RGB[status]
    except KeyError:
        raise ValueError(f"unknown sensor status {status!r}; expected one of {SENSOR_STATUSES}") from None
