"""The sensors' feedback logs (edge_client's --feedback-log): one JSON record per feedback received,
with its capture, server and arrival times (s) and round trip (ms)."""

from __future__ import annotations

import json
from pathlib import Path


def read_feedback_logs(logs: list[Path]) -> list[dict[str, float]]:
    """Every feedback record the sensors logged, in log order; missing logs are skipped."""
    return [json.loads(line) for path in logs if path.exists() for line in path.read_text().splitlines()]
