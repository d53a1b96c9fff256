"""On-disk cache of heavy intermediate results (reconstructions), keyed by footage and settings.

The key hashes the footage file's identity (path, size, modification time), the settings that
change the result, and the tracker's own source code, so a tracker upgrade never serves a
stale solve. Entries are written atomically; a corrupt entry is ignored and rebuilt.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from .atomic import atomic_path
from .reconstruction import Reconstruction

_TRACKING_DIR = Path(__file__).resolve().parent / "tracking"


def _code_digest() -> str:
    h = hashlib.sha256()
    for path in sorted(_TRACKING_DIR.rglob("*.py")):
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def footage_identity(path: str | os.PathLike) -> dict:
    p = Path(path).resolve()
    target = p if p.is_file() else p.parent if not p.is_dir() else p
    st = target.stat()
    return {"path": str(p), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def tracking_key(footage_path, settings: dict) -> str:
    payload = json.dumps({"footage": footage_identity(footage_path), "settings": settings, "code": _code_digest()},
                         sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:24]


def load_reconstruction(cache_dir, key: str) -> Reconstruction | None:
    path = Path(cache_dir) / f"track_{key}.npz"
    if not path.is_file():
        return None
    try:
        return Reconstruction.load_npz(path)
    except Exception:  # a damaged cache entry is rebuilt, never trusted
        return None


def save_reconstruction(cache_dir, key: str, rec: Reconstruction) -> None:
    with atomic_path(Path(cache_dir) / f"track_{key}.npz", suffix=".npz") as tmp:
        with open(tmp, "wb") as f:
            rec.save_npz(f)
