"""`smartedge server`: settings from the flags (else SMARTEDGE_* env), the chosen pipeline, uvicorn."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def make_pipeline(name: str) -> Any:
    if name == "passthrough":
        from server.fusion.passthrough import PassThroughPipeline

        return PassThroughPipeline()
    from server.fusion.pipeline import FusionPipeline, FusionSettings

    return FusionPipeline(FusionSettings())


def run_server(args: argparse.Namespace) -> int:
    from server.main import run
    from server.settings import Settings

    overrides: dict[str, Any] = {}
    if args.data_dir is not None:
        overrides["data_dir"] = Path(args.data_dir)
    if args.database_url is not None:
        overrides["database_url"] = args.database_url
    if args.dashboard_port is not None:
        overrides["dashboard_port"] = args.dashboard_port
    settings = Settings(**overrides)
    run(host=args.host, port=args.port, settings=settings, pipeline=make_pipeline(args.pipeline or "fusion"))
    return 0
