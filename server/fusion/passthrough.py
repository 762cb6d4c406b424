"""The trivial pipeline: no maths, but a real answer per frameset (empty scene, empty feedback).

It keeps the sensor ⇄ backend loop honest until FusionPipeline (same protocol) replaces it.
"""

from __future__ import annotations

import time
from collections.abc import Mapping

from api.camera import CameraModel
from api.messages import Feedback
from api.rest import SceneState
from server.fusion.types import Frameset, FusionOutput


class PassThroughPipeline:
    def process(
        self,
        frameset: Frameset,
        cameras: Mapping[str, CameraModel],
        pipeline_delay_s: Mapping[str, float],
        now_s: float,
    ) -> FusionOutput:
        t0 = time.perf_counter()
        scene = SceneState(frameset_id=frameset.frameset_id, capture_time_s=frameset.capture_time_s,
                           persons=[], sensors_in_frameset=sorted(frameset.views))
        feedback = {
            sid: Feedback(
                frameset_id=frameset.frameset_id,
                # Predicted for the sensor's next capture: its own capture time plus the loop delay.
                capture_time_s=view.percepts.capture_time_s + pipeline_delay_s.get(sid, 0.0),
                source_capture_time_s=view.percepts.capture_time_s,
                server_time_s=now_s,
                persons=[],
            )
            for sid, view in frameset.views.items()
        }
        return FusionOutput(scene=scene, feedback=feedback, fusion_ms=(time.perf_counter() - t0) * 1e3)
