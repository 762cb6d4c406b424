"""Persistent state (SQLAlchemy 2): sensors, cameras, calibration versions, map snapshots.

Routes and the hub call the plain functions in the submodules; no queries live elsewhere.
"""
