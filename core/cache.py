"""On-disk cache of heavy intermediate results (reconstructions), keyed by footage and settings.

The key hashes the footage's identity (path, its files' sizes and modification times), the settings that
change the result, and the tracker's own source code, so a tracker upgrade never serves a
stale solve. Entries are written atomically; a corrupt entry is ignored and rebuilt.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from .atomic import atomic_path
from .footage import FootageInfo
from .reconstruction import Reconstruction

_TRACKING_DIR = Path(__file__).resolve().parent / "tracking"


def _code_digest() -> str:
    h = hashlib.sha256()
    for path in sorted(_TRACKING_DIR.rglob("*.py")):
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def footage_identity(info: FootageInfo) -> dict:
    """The footage's path and each file it is read from (the video, or every frame of a sequence) with its size
    and modification time: frames overwritten in place leave their folder's own times unchanged."""
    files = info.files if info.kind == "sequence" else [info.path]
    stats = [os.stat(f) for f in files]
    return {"path": str(Path(info.path).resolve()),
            "files": [[Path(f).name, st.st_size, st.st_mtime_ns] for f, st in zip(files, stats)]}


def tracking_key(footage: FootageInfo, settings: dict) -> str:
    payload = json.dumps({"footage": footage_identity(footage), "settings": settings, "code": _code_digest()},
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
