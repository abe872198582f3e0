"""A gate for the server's search jobs, so that tests never depend on the machine's speed.

``create_app(on_progress=gate, clock=gate.clock)`` calls the gate from the search worker after every
iteration. From ``hold_from`` on, the gate holds the job there until the test lets it take one more
iteration (:meth:`JobGate.step`) or all of them (:meth:`JobGate.open`); the test's clock moves only
when the test moves it. A job the test must see running is therefore running, however fast the
machine is.
"""
from __future__ import annotations

import threading

HOLD_TIMEOUT_S = 120.0  # a test that fails before opening the gate does not leave the worker stuck


class JobGate:
    def __init__(self, hold_from: int = 1):
        self.hold_from = hold_from  # the first iteration at which a job is held
        self.now = 0.0  # the clock the server measures job time limits with
        self._cond = threading.Condition()
        self._held: int | None = None  # iteration of the job now held, if any
        self._permits = 0  # iterations the test has let through
        self._open = False

    def clock(self) -> float:
        return self.now

    def __call__(self, job) -> None:
        if job.iteration < self.hold_from:
            return
        with self._cond:
            if self._open:
                return
            self._held = job.iteration
            self._cond.notify_all()
            self._cond.wait_for(lambda: self._open or self._permits > 0, timeout=HOLD_TIMEOUT_S)
            if self._permits > 0:
                self._permits -= 1

    def wait_held(self, timeout: float = 60.0) -> int:
        """The iteration at which a job is held now (waits for one to reach the gate)."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._held is not None, timeout=timeout):
                raise AssertionError(f"no search job reached the gate in {timeout} s")
            return self._held

    def step(self) -> None:
        """Let the held job take one more iteration (it is then held again)."""
        with self._cond:
            self._held = None
            self._permits += 1
            self._cond.notify_all()

    def open(self) -> None:
        """Let every job run freely from now on."""
        with self._cond:
            self._held = None
            self._open = True
            self._cond.notify_all()
