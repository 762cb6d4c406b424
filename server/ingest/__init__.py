"""Ingest: the per-sensor socket state machine and the time synchronisation into framesets."""
