"""`smartedge detect`: JSON per image, overlay file, greyscale input, unreadable files."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import pytest

from edge_client.detect_cli import add_detect_arguments, run_detect

DATA = Path(__file__).resolve().parents[1] / "data"


def parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_detect_arguments(p)
    return p.parse_args(argv)


def test_json_and_overlay(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ov.png"
    imgs = [str(DATA / "astronaut.jpg"), str(DATA / "cameraman.png")]
    assert run_detect(parse([*imgs, "--json", "--draw", str(out)])) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [x["image"] for x in lines] == imgs
    for rec in lines:
        (person,) = rec["persons"]
        assert len(person["box"]) == 4 and 0 < person["score"] <= 1
        assert len(person["keypoints"]) == 17 and all(len(k) == 3 for k in person["keypoints"])
    nose = lines[0]["persons"][0]["keypoints"][0]
    assert 200 <= nose[0] <= 245 and 105 <= nose[1] <= 150 and nose[2] > 0.3
    for stem in ("astronaut", "cameraman"):
        ov = cv2.imread(str(tmp_path / f"ov_{stem}.png"))
        assert ov is not None and ov.shape == (512, 512, 3)


def test_text_output_and_bad_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "nope.png"
    bad.write_bytes(b"not an image")
    assert run_detect(parse([str(DATA / "grace_hopper.jpg"), str(bad)])) == 2
    cap = capsys.readouterr()
    assert "1 person(s)" in cap.out and "l_shoulder" in cap.out and "cannot read" in cap.err


def test_missing_file_is_named_as_missing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run_detect(parse([str(tmp_path / "absent.png")])) == 2
    assert "absent.png: no such file" in capsys.readouterr().err
