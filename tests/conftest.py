"""Shared pytest setup: the repository root on sys.path and the real-data folder fixture."""

import os
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]

# pyproject's `pythonpath = ["."]` does the same under pytest's own config; this keeps `import core`
# working when the tests are run with another rootdir or config.
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """The real-data folder: $ROIFMAP_DATA, else ../shared/data beside the repo; skips when absent."""
    path = Path(os.environ.get("ROIFMAP_DATA", REPO_ROOT / ".." / "shared" / "data"))
    if not path.is_dir():
        pytest.skip(f"real data not found at {path}; set ROIFMAP_DATA")
    return path
