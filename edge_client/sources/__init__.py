"""Sensor sources: where a sensor's observations come from (sim, replay, shelf, camera …)."""
