"""A job on a worker thread, polled from the main thread (the operators' modal timer).

The worker runs pure computation (no bpy); the main thread polls progress and, when the job is
done, gets its result or re-raises its exception — so only the main thread ever touches bpy.
`ModalDriver` is the modal operators' event logic, kept apart from the operator so it can be
driven (and tested) with any window manager and workspace.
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


class ModalDriver:
    """Feeds a modal operator's events to a BackgroundJob: a timer polls progress into the window
    manager's progress bar and the status bar; ESC asks the job to cancel."""

    def __init__(self, job: BackgroundJob, window_manager, window=None, workspace=None, interval_s: float = 0.1):
        self.job, self._wm, self._workspace = job, window_manager, workspace
        self._timer = window_manager.event_timer_add(interval_s, window=window)
        window_manager.progress_begin(0, 100)

    def handle(self, event_type: str) -> str:
        """The modal return value ('RUNNING_MODAL', 'PASS_THROUGH'), or 'DONE' once the job has
        ended and the progress display is cleared (then call `job.result()`)."""
        if event_type == "ESC":
            self.job.cancel()
            self._status(f"AR Scene: cancelling after {self.job.message.lower()} ...")
            return "RUNNING_MODAL"  # the key is ours while the job runs
        if event_type != "TIMER":
            return "PASS_THROUGH"
        self._wm.progress_update(int(self.job.fraction * 100))
        self._status(f"AR Scene: {self.job.message} (Esc to cancel)")
        if not self.job.done:
            return "RUNNING_MODAL"
        self._wm.event_timer_remove(self._timer)
        self._wm.progress_end()
        self._status(None)
        return "DONE"

    def _status(self, text: str | None) -> None:
        if self._workspace is not None:
            self._workspace.status_text_set(text)
