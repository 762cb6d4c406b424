"""Online marker-free extrinsic calibration from person keypoints (mission §3, issue 5).

filter → associate → hypotheses → optimise → refine, composed by run.CalibrationEngine; run.CalibrationRun
is the live job fed by the hub's frameset listener. Nothing here imports FastAPI.
"""
