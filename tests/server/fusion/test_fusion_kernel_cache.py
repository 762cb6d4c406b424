"""The fusion package drops numba's kernel cache when any of its sources changed."""

from __future__ import annotations

from pathlib import Path

from server.fusion import _drop_stale_kernel_cache


def test_cache_is_kept_while_sources_are_unchanged_and_dropped_after_any_change(tmp_path: Path) -> None:
    (tmp_path / "kernel.py").write_text("x = 1\n")
    (tmp_path / "helper.py").write_text("y = 2\n")
    cache = tmp_path / "__pycache__"
    cache.mkdir()
    kernel_cache = cache / "kernel.f-1.py311.nbi"
    kernel_cache.write_text("old")
    _drop_stale_kernel_cache(tmp_path)  # no stamp yet: whatever is cached is of unknown sources
    assert not kernel_cache.exists()
    kernel_cache.write_text("compiled")
    _drop_stale_kernel_cache(tmp_path)
    assert kernel_cache.exists(), "unchanged sources keep the cache"
    (tmp_path / "helper.py").write_text("y = 3\n")  # only the helper another file inlines
    _drop_stale_kernel_cache(tmp_path)
    assert not kernel_cache.exists()
