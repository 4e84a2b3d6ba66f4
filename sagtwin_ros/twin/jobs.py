"""Worker processes for the identification's order grids, numerical warnings as counted notes, and
BLAS held to one thread while the fits run (:func:`blas_single_thread`).

:func:`job_pool` gives the executor the order selections submit their fits to: ``workers``
spawned processes (spawn, not fork: a forked child of a process whose OpenMP pool is running can
hang), or, with one worker, an executor that runs each job at once in the calling thread. A job is
``submit(run_job, where, fn, *args)``: :func:`run_job` calls ``fn(*args)`` with the warnings it
raises recorded, and returns a :class:`JobResult` (the value, the seconds it took, the notes).
Results do not depend on the number of workers: every fit runs the same single-threaded code.

Warnings. Numerical warnings (scipy's ``LinAlgWarning`` for an ill-conditioned step, numpy's
``RuntimeWarning``, torch's ``UserWarning``) are not user errors and must not print raw
tracebacks on the console: :class:`WarningRecorder` records them instead (every occurrence,
with where it was raised), and :func:`summarise_notes` turns them into one line per kind,
counted, e.g. ``12 x LinAlgWarning in regulatory order 8 (regulatory.py:1090): Ill-conditioned
matrix ...``. A worker process installs a recorder for its whole life (:func:`_init_worker`), so
that warnings raised while it imports its modules are recorded too and reported with the next job.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import time
import warnings
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Executor, Future, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

try:  # optional: keeps BLAS single-threaded during identification (see blas_single_thread)
    from threadpoolctl import ThreadpoolController
except ImportError:  # pragma: no cover - the fallback only loses speed on a loaded machine
    ThreadpoolController = None

_ACTIVE: WarningRecorder | None = None  # the recorder installed in this process, if any


@dataclass(frozen=True)
class Note:
    """One kind of warning: ``count`` occurrences of ``category: message`` at ``location`` in ``where``."""

    where: str
    category: str
    message: str
    location: str
    count: int = 1

    def text(self) -> str:
        """One line: ``N x Category in where (file:line): message``."""
        return f"{self.count} x {self.category} in {self.where} ({self.location}): {self.message}"

    def to_dict(self) -> dict[str, Any]:
        return {
            "where": self.where,
            "category": self.category,
            "message": self.message,
            "location": self.location,
            "count": self.count,
        }


class WarningRecorder:
    """Record every warning raised in this process (all threads) while installed, tagged ``where``.

    Install it from the main thread only (it replaces :func:`warnings.showwarning` and the filters,
    which are process-wide); ``where`` may be changed while installed (each job sets its own).
    """

    def __init__(self, where: str = "") -> None:
        self.where = where
        self.notes: list[Note] = []
        self._saved: Any = None

    def _show(self, message: Any, category: type, filename: str, lineno: int, *_: Any, **__: Any) -> None:
        text = " ".join(str(message).split())
        if len(text) > 160:
            text = text[:157] + "..."
        self.notes.append(Note(self.where, category.__name__, text, f"{Path(filename).name}:{lineno}"))

    def install(self) -> WarningRecorder:
        global _ACTIVE
        self._saved = (warnings.showwarning, list(warnings.filters), _ACTIVE)
        warnings.simplefilter("always")
        warnings.showwarning = self._show
        _ACTIVE = self
        return self

    def uninstall(self) -> None:
        global _ACTIVE
        if self._saved is not None:
            warnings.showwarning, filters, _ACTIVE = self._saved
            warnings.filters[:] = filters
            warnings._filters_mutated()  # type: ignore[attr-defined]
            self._saved = None

    def drain(self) -> list[Note]:
        """The notes recorded so far (and forget them)."""
        out, self.notes = self.notes, []
        return out

    def __enter__(self) -> WarningRecorder:
        return self.install()

    def __exit__(self, *exc: object) -> None:
        self.uninstall()


def summarise_notes(notes: Iterable[Note]) -> list[Note]:
    """Identical notes (where, category, message, location) merged and counted, in first-seen order."""
    merged: dict[tuple[str, str, str, str], int] = {}
    for n in notes:
        key = (n.where, n.category, n.message, n.location)
        merged[key] = merged.get(key, 0) + n.count
    return [Note(*key, count=c) for key, c in merged.items()]


@dataclass
class JobResult:
    """What :func:`run_job` returns: ``value``, the job's wall time ``seconds`` and its warning notes."""

    value: Any
    seconds: float
    notes: list[Note] = field(default_factory=list)


_IN_WORKER = False


def _init_worker() -> None:
    """Worker start-up: record warnings for the life of the process (module imports included)."""
    global _IN_WORKER
    _IN_WORKER = True
    WarningRecorder("worker start-up").install()


def run_job(where: str, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> JobResult:
    """``fn(*args, **kwargs)`` with its warnings tagged ``where`` (module level, so picklable).

    In a worker process the warnings come back as the result's ``notes``; in the calling process
    (one worker) they go to the caller's installed :class:`WarningRecorder`, if any, tagged
    ``where`` while the job runs (the result's ``notes`` are then empty).
    """
    t0 = time.perf_counter()
    rec = _ACTIVE
    if rec is None:
        return JobResult(fn(*args, **kwargs), time.perf_counter() - t0)
    early = rec.drain() if _IN_WORKER else []
    before = rec.where
    rec.where = where
    try:
        value = fn(*args, **kwargs)
    finally:
        rec.where = before
    notes = early + rec.drain() if _IN_WORKER else []
    return JobResult(value, time.perf_counter() - t0, notes)


class _Deferred(Future):
    """A future whose call runs in the calling thread when its result is first asked for."""

    def __init__(self, fn: Callable[..., Any], args: tuple, kwargs: dict[str, Any]) -> None:
        super().__init__()
        self._call: tuple | None = (fn, args, kwargs)

    def result(self, timeout: float | None = None) -> Any:
        if self._call is not None:
            fn, args, kwargs = self._call
            self._call = None
            try:
                self.set_result(fn(*args, **kwargs))
            except BaseException as exc:  # noqa: BLE001 - handed to the caller through the future
                self.set_exception(exc)
        return super().result(timeout)


class InlineExecutor(Executor):
    """One worker: each submitted call runs in the calling thread when its result is asked for.

    (Deferred, so that a caller reporting progress per result sees each fit as it finishes; do
    not pass these futures to :func:`concurrent.futures.as_completed`.)
    """

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future:  # type: ignore[override]
        return _Deferred(fn, args, kwargs)


def completed(futures: Iterable[Future], poll_s: float = 0.5) -> Iterator[Future]:
    """``futures`` as they finish, cancelled ones included (then their ``result()`` raises).

    Like :func:`concurrent.futures.as_completed`, which never wakes for a future cancelled by
    ``shutdown(cancel_futures=True)`` (its waiters are not notified): this one re-checks every
    ``poll_s`` seconds. With :class:`InlineExecutor` futures it yields them in order (each then
    runs when its result is asked for).
    """
    pending = list(futures)
    if pending and isinstance(pending[0], _Deferred):
        yield from pending
        return
    while pending:
        done, _ = wait(pending, timeout=poll_s, return_when=FIRST_COMPLETED)
        done |= {f for f in pending if f.done()}
        for f in [f for f in pending if f in done]:
            pending.remove(f)
            yield f


def default_workers() -> int:
    """``min(2, CPU count)``: the order grids' default number of worker processes."""
    return max(1, min(2, os.cpu_count() or 1))


@contextmanager
def job_pool(workers: int | None = None) -> Iterator[Executor]:
    """An executor for identification jobs: ``workers`` spawned processes, or inline for one."""
    n = default_workers() if workers is None else max(1, int(workers))
    if n <= 1:
        yield InlineExecutor()
        return
    pool = ProcessPoolExecutor(max_workers=n, mp_context=mp.get_context("spawn"), initializer=_init_worker)
    try:
        yield pool
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def is_parallel(executor: Executor) -> bool:
    """True when ``executor`` runs jobs in other processes (not :class:`InlineExecutor`)."""
    return not isinstance(executor, InlineExecutor)


_THREADPOOLS: Any = None


def blas_single_thread() -> contextlib.AbstractContextManager[Any]:
    """Limit BLAS to one thread for the identification's many mid-sized products.

    On a small machine that is busy with other work, multi-threaded OpenBLAS products of the
    size used here (e.g. ``J^T J`` of 50,000 x 100) were measured 10 to 100 times slower than
    single-threaded ones (threads waiting on each other); single-threaded they are consistent.
    Needs ``threadpoolctl``; without it this does nothing.
    """
    global _THREADPOOLS
    if ThreadpoolController is None:
        return contextlib.nullcontext()
    if _THREADPOOLS is None:
        _THREADPOOLS = ThreadpoolController()
    return _THREADPOOLS.limit(limits=1, user_api="blas")
