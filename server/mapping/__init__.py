"""The allocentric semantic voxel map: sparse voxels, ray traversal, prior import, occlusion tests,
persistence. Pure numpy/numba; nothing here imports FastAPI."""
