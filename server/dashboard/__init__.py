"""The live 3D view (viser) served by the backend process: cameras, fused skeletons, trails."""

from server.dashboard.dashboard import Dashboard
from server.dashboard.feeder import DashboardFeeder, FeederStats, SceneSink
from server.dashboard.palette import SensorStatus

__all__ = ["Dashboard", "DashboardFeeder", "FeederStats", "SceneSink", "SensorStatus"]
