"""Shared output of every benchmark: an aligned table, then one JSON object as the last line."""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import numpy as np


def percentiles(values: Sequence[float], qs: Sequence[int] = (50, 95)) -> dict[str, float | None]:
    if len(values) == 0:
        return {f"p{q}": None for q in qs}
    arr = np.asarray(values, dtype=np.float64)
    return {f"p{q}": round(float(np.percentile(arr, q)), 3) for q in qs}


def print_table(rows: Sequence[tuple[str, str]], title: str) -> None:
    width = max(len(k) for k, _ in rows)
    print(title)
    print("-" * len(title))
    for key, value in rows:
        print(f"{key:<{width}}  {value}")


def print_summary(summary: dict[str, Any]) -> None:
    """The last output line: one JSON object (the keys the issue names)."""
    print(json.dumps(summary, separators=(",", ":")), flush=True)
