"""Progress and cancel callbacks shared by every long-running core function.

`progress(fraction, message)` gets a fraction in [0, 1]; `should_cancel()` returns
True when the user asked to stop. Core calls `check_cancel` at safe points and
raises `Cancelled`, so callers never see half-finished results.
"""
from __future__ import annotations

from typing import Callable, Optional

from .errors import Cancelled

ProgressFn = Callable[[float, str], None]
CancelFn = Callable[[], bool]


def no_progress(fraction: float, message: str) -> None:
    """Default progress callback: ignore."""


def never_cancel() -> bool:
    """Default cancel callback: never."""
    return False


def check_cancel(should_cancel: Optional[CancelFn]) -> None:
    if should_cancel is not None and should_cancel():
        raise Cancelled("cancelled by the user")


def sub_progress(progress: ProgressFn, start: float, end: float) -> ProgressFn:
    """Map a stage's own 0..1 progress onto [start, end] of the caller's bar."""

    def report(fraction: float, message: str) -> None:
        progress(start + (end - start) * min(max(fraction, 0.0), 1.0), message)

    return report
