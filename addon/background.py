"""A job on a worker thread, polled from the main thread (the operators' modal timer).

The worker runs pure computation (no bpy); the main thread polls progress and, when the job is
done, gets its result or re-raises its exception — so only the main thread ever touches bpy.
"""
from __future__ import annotations

import threading
from typing import Any, Callable

from ..core.progress import CancelFn, ProgressFn

Job = Callable[[ProgressFn, CancelFn], Any]


class BackgroundJob:
    def __init__(self, job: Job, name: str = "ar_scene.job"):
        self.fraction, self.message = 0.0, "Starting"
        self._cancel = threading.Event()
        self._result: Any = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, args=(job,), daemon=True, name=name)
        self._thread.start()

    def _run(self, job: Job) -> None:
        try:
            self._result = job(self._progress, self._cancel.is_set)
        except BaseException as exc:  # handed to the main thread by result()
            self._error = exc

    def _progress(self, fraction: float, message: str) -> None:
        self.fraction, self.message = fraction, message

    def cancel(self) -> None:
        """Ask the job to stop at its next check (it raises core.errors.Cancelled)."""
        self._cancel.set()

    @property
    def done(self) -> bool:
        return not self._thread.is_alive()

    def wait(self, timeout: float | None = None) -> bool:
        self._thread.join(timeout)
        return self.done

    def result(self) -> Any:
        """The job's return value; re-raises what the job raised. Only once `done`."""
        if not self.done:
            raise RuntimeError("the job is still running")
        if self._error is not None:
            raise self._error
        return self._result
