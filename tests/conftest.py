"""Suite-wide fixtures."""

from __future__ import annotations

import gc
from collections.abc import Iterator

import pytest


@pytest.fixture(autouse=True)
def _collect_garbage_per_test() -> Iterator[None]:
    """Collect after every test, so an unclosed socket or file warns (warnings are errors) in the
    test that leaked it rather than in whichever test the garbage collector happens to run in."""
    yield
    gc.collect()
