"""The pipeline's stages run with numpy's BLAS held to one thread, and give the caller's setting back."""
from pathlib import Path

import pytest
from threadpoolctl import threadpool_info

import core.tracking.pipeline as tracking_pipeline
from core.footage import open_footage
from core.tracking import track

DATA = Path(__file__).resolve().parents[1] / "data"


def _blas_threads() -> list[int]:
    return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]


def test_tracking_holds_blas_to_one_thread_and_restores_it(monkeypatch):
    before, seen = _blas_threads(), []
    assert before, "numpy's BLAS library was not found"

    def front_end(*args, **kwargs):  # the tracker's first step: look at the limit, then stop
        seen.append(_blas_threads())
        raise RuntimeError("stop here")

    monkeypatch.setattr(tracking_pipeline, "FrontEnd", front_end)
    with pytest.raises(RuntimeError, match="stop here"):
        track(open_footage(DATA / "h264.mp4"))
    assert seen == [[1] * len(before)]
    assert _blas_threads() == before  # restored even though the stage raised
