"""Search jobs: a bounded queue of key-pose searches run on a small thread pool of their own, never
on the event loop.

A job reports progress through :func:`dcmm.search.search_keys`' callback (:func:`run_job`), which is
also how it is cancelled or stopped at its time limit. The job clock and an ``on_progress(job)``
hook are injectable: tests hold a job at a known iteration and move time on, so that no test
depends on the machine's speed (``tests/jobgate.py``).

Threads: torch's thread count is process-wide. The workers (``workers`` of them) and the request
threads run their searches at the count the process set once at start (``dcmm serve --threads``,
:func:`dcmm.cli.main`); :func:`dcmm.search.search_keys` never changes it, so no worker's search
resets another's.
"""
from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

from fastapi import HTTPException

from dcmm.search import SearchResult
from dcmm.server.schemas import JobStatus
from dcmm.server.sessions import Item, Session

Progress = Callable[[int, float], bool]  # (iteration, best error) -> stop now?
Search = Callable[[Progress], SearchResult]  # runs a search, reporting through the callback
Finish = Callable[["Job", SearchResult], Item]  # stores a finished search's result


@dataclass
class Job:
    id: str
    max_iter: int
    time_limit: float
    status: str = "queued"
    iteration: int = 0
    best_error: float | None = None
    created: float = field(default_factory=time.monotonic)
    started: float | None = None
    finished: float | None = None
    result_id: str | None = None
    stop_reason: str | None = None
    error: str | None = None
    cancel: threading.Event = field(default_factory=threading.Event)
    owner: Session | None = None  # the session that started it (only it sees the job and gets the result)

    def to_json(self) -> JobStatus:
        end = self.finished or time.monotonic()
        return JobStatus(id=self.id, status=self.status, iteration=self.iteration, max_iter=self.max_iter,
                         best_error=self.best_error, elapsed_s=(end - self.started) if self.started else 0.0,
                         result_id=self.result_id, stop_reason=self.stop_reason, error=self.error)

    @property
    def active(self) -> bool:
        return self.status in ("queued", "running")

    def stop(self) -> None:
        """Cancel a queued or running job (a queued one ends now, a running one at its next
        iteration); a finished job stays as it is."""
        if self.active:
            self.cancel.set()
            if self.status == "queued":
                self.end("cancelled", "cancelled")

    def end(self, status: str, stop_reason: str | None = None, error: str | None = None) -> None:
        self.status, self.finished = status, time.monotonic()
        self.stop_reason, self.error = stop_reason or self.stop_reason, error


def finite(v: float | None) -> float | None:
    """``v`` as a float, or None for None, NaN and infinities (JSON has no such numbers)."""
    return float(v) if v is not None and math.isfinite(v) else None


def run_job(job: Job, search: Search, tol: float, finish: Finish, clock: Callable[[], float] = time.monotonic,
            on_progress: Callable[[Job], None] | None = None) -> None:
    """Run ``search`` as ``job``: progress after every iteration, stop when the job is cancelled or
    ``clock`` passes its time limit, then ``finish(job, result)`` stores the result (its id becomes
    the job's). A search (or a result) that fails marks the job failed; the worker goes on."""
    if job.cancel.is_set():
        return job.end("cancelled", "cancelled")
    job.status, job.started = "running", time.monotonic()
    started = clock()

    def progress(iteration: int, best: float) -> bool:
        job.iteration, job.best_error = iteration, finite(best)
        if on_progress is not None:
            on_progress(job)
        if job.cancel.is_set():
            job.stop_reason = "cancelled"
            return True
        if clock() - started > job.time_limit:
            job.stop_reason = "time_limit"
            return True
        return False

    try:
        r = search(progress)
        if job.cancel.is_set():
            return job.end("cancelled", "cancelled")
        job.stop_reason = job.stop_reason or ("converged" if r.error < tol else "max_iter")
        item = finish(job, r)
    except Exception as e:  # noqa: BLE001 - reported through the job, the server goes on
        return job.end("failed", error=f"{type(e).__name__}: {e}")
    job.iteration, job.best_error = r.iterations, finite(r.error)
    job.result_id, job.status, job.finished = item.id, "done", time.monotonic()


MAX_PENDING_PER_SESSION = 32


class JobQueue:
    """The server's jobs by id: at most ``max_pending`` queued or running, ``workers`` at once; the
    oldest finished ones are forgotten beyond ``max(1000, max_pending)``."""

    def __init__(self, workers: int, max_pending: int, clock: Callable[[], float] = time.monotonic,
                 on_progress: Callable[[Job], None] | None = None):
        self.max_pending, self.clock, self.on_progress = max_pending, clock, on_progress
        self.jobs: OrderedDict[str, Job] = OrderedDict()
        self._lock = threading.Lock()
        self._executor = ThreadPoolExecutor(max_workers=max(1, workers), thread_name_prefix="dcmm-search")

    def submit(self, job: Job, search: Search, tol: float, finish: Finish) -> Job:
        """Register ``job`` (429 when too many wait) and queue its search."""
        self._register(job)
        self._executor.submit(run_job, job, search, tol, finish, self.clock, self.on_progress)
        return job

    def _register(self, job: Job) -> None:
        with self._lock:
            if sum(j.active for j in self.jobs.values()) >= self.max_pending:
                raise HTTPException(429, f"{self.max_pending} searches are already waiting or running; "
                                         "try again later or cancel one")
            mine = sum(j.active and j.owner is job.owner for j in self.jobs.values())
            if mine >= MAX_PENDING_PER_SESSION:  # one page (or script) cannot fill the queue for the others
                raise HTTPException(429, f"this session has {mine} searches waiting or running; wait for one or "
                                         "cancel one")
            self.jobs[job.id] = job
            while len(self.jobs) > max(1000, self.max_pending):  # forget the oldest finished jobs
                old = next((k for k, j in self.jobs.items() if not j.active), None)
                if old is None:
                    break
                del self.jobs[old]

    def get(self, session: Session, job_id: str) -> Job:
        """The session's job ``job_id``; 404 for an unknown id or another session's job."""
        with self._lock:
            job = self.jobs.get(job_id)
        if job is None or job.owner is not session:
            raise HTTPException(404, f"no job with id {job_id!r}")
        return job

    def shutdown(self) -> None:
        """Cancel every job and stop the workers (the app's shutdown)."""
        with self._lock:
            for job in self.jobs.values():
                job.cancel.set()
        self._executor.shutdown(wait=False, cancel_futures=True)
