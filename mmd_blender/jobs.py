"""A background job: one function on a worker thread, with progress, cancel and the outcome kept for the
main thread to pick up (Blender data may only be touched from the main thread). No bpy.
"""
from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

Work = Callable[[Callable[[int, int], None], threading.Event], Any]


class Job:
    """Run ``work(progress, cancel)`` on a daemon thread; poll ``done`` / ``progress`` from the UI."""

    def __init__(self, work: Work, name: str = "mmd-job") -> None:
        self._work = work
        self.cancel_event = threading.Event()
        self._lock = threading.Lock()
        self._progress = (0, 0)
        self.result: Any = None
        self.error: BaseException | None = None
        self._finished = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def _report(self, done: int, total: int) -> None:
        with self._lock:
            self._progress = (int(done), int(total))

    def _run(self) -> None:
        try:
            self.result = self._work(self._report, self.cancel_event)
        except BaseException as ex:  # handed to the main thread, which reports it
            self.error = ex
        finally:
            self._finished.set()

    def start(self) -> "Job":
        self._thread.start()
        return self

    def run_here(self) -> "Job":
        """Run synchronously in the calling thread (headless Blender: no timers to poll with)."""
        self._run()
        return self

    def cancel(self) -> None:
        self.cancel_event.set()

    @property
    def done(self) -> bool:
        return self._finished.is_set()

    @property
    def progress(self) -> tuple[int, int]:
        with self._lock:
            return self._progress

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the work has finished (or timeout); True when it has."""
        return self._finished.wait(timeout)
