"""Multi-view fusion: framesets in, fused scene and per-sensor feedback out. No FastAPI here."""
