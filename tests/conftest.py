"""Shared test set-up: the repo root on sys.path (so `import core` works) and test data paths."""
from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

#: ../shared beside the checkout (developer machines and CI); AR_SHARED overrides it.
SHARED = Path(os.environ.get("AR_SHARED", REPO.parent / "shared"))
YCB = SHARED / "data" / "ycb"


@pytest.fixture(scope="session")
def ycb_dir() -> Path:
    if not YCB.is_dir():
        pytest.skip(f"YCB scans not found at {YCB} (set AR_SHARED)")
    return YCB
