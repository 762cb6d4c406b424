"""Append-only JSON-lines log of fused scenes (one `SceneState` per line), for benchmarks and replays."""

from __future__ import annotations

import threading
from pathlib import Path

from api.rest import SceneState


class SceneLog:
    """Written from the pipeline thread; each line is flushed so a crash loses at most one scene."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(path, "a", encoding="utf-8")  # noqa: SIM115 - closed in close()
        self._lock = threading.Lock()

    def write(self, scene: SceneState) -> None:
        line = scene.model_dump_json() + "\n"
        with self._lock:
            if not self._file.closed:
                self._file.write(line)
                self._file.flush()

    def close(self) -> None:
        with self._lock:
            self._file.close()
