"""Results kept on disk by content, bounded in size: the spectra (core.spectra) and the pairwise stage's edges
(core.network) persist across runs and processes, so that a run with another ROI redoes only what the ROI
changes. Each entry is one .npz file named by a hash of everything its result depends on; reading an entry
touches it, and storing one prunes the least recently used files beyond the folder's byte budget.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

DEFAULT_MAX_BYTES = 2 * 2**30


def content_key(*parts) -> str:
    """A hex digest of arrays (their dtype, shape and bytes), strings and numbers, in order; None counts too."""
    h = hashlib.sha1()
    for part in parts:
        if isinstance(part, np.ndarray):
            h.update(f"{part.dtype.str}{part.shape}".encode())
            h.update(np.ascontiguousarray(part).tobytes())
        else:
            h.update(repr(part).encode())
        h.update(b"|")
    return h.hexdigest()


class DiskCache:
    """A folder of .npz entries of at most ``max_bytes`` in all (least recently used pruned first)."""

    def __init__(self, folder, max_bytes: int = DEFAULT_MAX_BYTES):
        if max_bytes <= 0:
            raise ValueError(f"cache budget must be positive, got {max_bytes} bytes")
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.max_bytes = int(max_bytes)

    def load(self, key: str) -> dict[str, np.ndarray] | None:
        """The arrays stored under ``key``, or None (absent, or unreadable: a partial write of another process)."""
        file = self.folder / f"{key}.npz"
        try:
            with np.load(file, allow_pickle=False) as data:
                arrays = {name: data[name] for name in data.files}
            _touch(file)
        except (OSError, KeyError, ValueError):
            return None
        return arrays

    def store(self, key: str, arrays: dict) -> None:
        """Write the entry (to a temporary file renamed into place, so a reader never sees half of it), then prune."""
        fd, tmp = tempfile.mkstemp(dir=self.folder, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as out:
                np.savez(out, **arrays)
            os.replace(tmp, self.folder / f"{key}.npz")
            _touch(self.folder / f"{key}.npz")
        except OSError as exc:
            warnings.warn(f"disk cache: could not write to {self.folder} ({exc})", stacklevel=2)
            Path(tmp).unlink(missing_ok=True)
            return
        self.prune(keep=key)

    def prune(self, keep: str | None = None) -> None:
        """Delete the least recently used entries until the folder's entries fit the budget (``keep`` stays)."""
        entries = []
        for file in self.folder.glob("*.npz"):
            try:
                stat = file.stat()
            except OSError:
                continue  # removed by another process meanwhile
            entries.append((stat.st_mtime, stat.st_size, file))
        total = sum(size for _, size, _ in entries)
        for _, size, file in sorted(entries, key=lambda e: e[0]):
            if total <= self.max_bytes:
                break
            if file.stem != keep:
                file.unlink(missing_ok=True)
                total -= size


def _touch(file: Path) -> None:
    """Mark the entry most recently used. An explicit time: the kernel stamps files with a coarse clock (a few
    ms), too coarse to order entries used in quick succession."""
    now = time.time_ns()
    os.utime(file, ns=(now, now))


__all__ = ["DEFAULT_MAX_BYTES", "DiskCache", "content_key"]
