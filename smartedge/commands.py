"""`smartedge server`: settings from the flags (else SMARTEDGE_* env), the chosen pipeline, uvicorn."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def make_pipeline(name: str, publish_after: int | None = None) -> Any:
    if name == "passthrough":
        from server.fusion.passthrough import PassThroughPipeline

        return PassThroughPipeline()
    from server.fusion.pipeline import FusionPipeline, FusionSettings

    settings = FusionSettings()
    if publish_after is not None:
        settings.min_hits_to_publish = publish_after
    return FusionPipeline(settings)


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
    pipeline = make_pipeline(args.pipeline or "fusion", args.publish_after)
    run(host=args.host, port=args.port, settings=settings, pipeline=pipeline)
    return 0
