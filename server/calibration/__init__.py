"""Online marker-free extrinsic calibration from person keypoints (mission §3, issue 5).

filter → associate → hypotheses → optimise → refine online, bundle (with resect before it) over the
archive, composed by engine.CalibrationEngine; run.CalibrationRun is the live job fed by the hub's frameset
listener. Nothing here imports FastAPI.
"""
