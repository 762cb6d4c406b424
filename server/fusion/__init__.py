"""Multi-view fusion: framesets in, fused scene and per-sensor feedback out. No FastAPI here."""

from __future__ import annotations

import hashlib
from pathlib import Path


def _drop_stale_kernel_cache(package_dir: Path) -> None:
    """numba re-validates a cached kernel against its own file only, so a kernel would keep the
    old code of a helper it inlines from another module here (smallmat, blocktree). The cache is
    dropped whenever any source of this package changed since it was written."""
    cache = package_dir / "__pycache__"
    digest = hashlib.sha256()
    for source in sorted(package_dir.glob("*.py")):
        digest.update(source.name.encode() + b"\0" + source.read_bytes())
    stamp = cache / "numba-sources.sha256"
    try:
        if stamp.read_text() == digest.hexdigest():
            return
    except OSError:
        pass
    try:
        cache.mkdir(exist_ok=True)
        for entry in [*cache.glob("*.nbi"), *cache.glob("*.nbc")]:
            entry.unlink(missing_ok=True)
        stamp.write_text(digest.hexdigest())
    except OSError:  # a read-only install: numba falls back to its own cache location
        pass


_drop_stale_kernel_cache(Path(__file__).parent)
