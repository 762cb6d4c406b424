"""The `smartedge` parser: heavy modules load only for the command that needs them."""

from __future__ import annotations

import subprocess
import sys

import pytest

from smartedge.cli import build_parser

PROBE = """
import sys
from smartedge.cli import build_parser
argv = sys.argv[1:]
build_parser(argv).parse_args(argv)
print(",".join(m for m in ("numba", "onnxruntime") if m in sys.modules))
"""


def loaded_heavy_modules(*argv: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", PROBE, *argv], capture_output=True, text=True, check=True)
    return {m for m in out.stdout.strip().split(",") if m}


def test_server_command_loads_neither_numba_nor_onnxruntime() -> None:
    assert loaded_heavy_modules("server", "--port", "8123") == set()


def test_bench_map_loads_numba_for_its_options() -> None:
    assert "numba" in loaded_heavy_modules("bench", "map", "--seconds", "3")


@pytest.mark.parametrize(("argv", "dest", "value"), [
    (["bench", "edge", "--frames", "5"], "frames", 5),
    (["bench", "map", "--seconds", "3"], "seconds", 3.0),
    (["bench", "calib", "--seeds", "2"], "seeds", 2),
])
def test_lazily_built_bench_parses_its_options(argv: list[str], dest: str, value: float) -> None:
    args = build_parser(argv).parse_args(argv)
    assert getattr(args, dest) == value and callable(args.func)


def test_full_parser_knows_every_command() -> None:
    parser = build_parser()  # no command line: everything is built (docs, completion)
    for argv in (["bench", "map", "--seconds", "3"], ["detect", "x.png", "--json"], ["server", "--port", "1"]):
        assert callable(parser.parse_args(argv).func)
