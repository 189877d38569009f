"""The worker processes of a local render: they die with the render, and stop at once.

A render's bakes, tiles and assemblies run in spawned processes
(concurrent.futures). Each worker

- dies when the render process dies, however it dies (SIGKILL included): on
  Linux the kernel sends it SIGKILL when its parent exits
  (``prctl(PR_SET_PDEATHSIG)``); elsewhere a thread polls the parent's pid;
- ignores SIGINT, so that Ctrl-C (which reaches the whole process group) is
  the render's to handle: the render cancels what is queued and terminates
  the workers itself, instead of each worker finishing its task.

When the workers are gone, nothing else holds the pipe of multiprocessing's
resource tracker, so the tracker process exits too; the workers register
nothing with it (their locks are unnamed), so a killed worker leaves it
nothing to clean up.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import time
import concurrent.futures.process
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any, Callable

#: linux/prctl.h
PR_SET_PDEATHSIG = 1
#: How often a worker without PR_SET_PDEATHSIG checks that its parent lives.
PARENT_POLL_S = 0.2
#: How long stopping waits for a terminated worker before it kills it.
TERMINATE_GRACE_S = 0.5


def _set_parent_death_signal() -> bool:
    """Ask the kernel to SIGKILL this process when its parent exits (Linux)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _watch_parent(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(PARENT_POLL_S)
    os._exit(1)


def die_with_parent(parent_pid: int) -> None:
    """Make this process end when ``parent_pid`` (its parent) ends."""
    if not _set_parent_death_signal():
        threading.Thread(target=_watch_parent, args=(parent_pid,), name="pointsss-parent-watch",
                         daemon=True).start()
    if os.getppid() != parent_pid:  # the parent died before the signal was set up
        os._exit(1)


def _unnamed_locks() -> None:
    """Make the locks libraries create in this worker (numcodecs' blosc mutex)
    unnamed semaphores, as under fork: a named one is registered with the
    render's resource tracker, and a killed worker would leave it for the
    tracker to remove with a warning. No lock of a worker is shared with
    another process, so an unnamed one does the same; workers start no
    processes of their own."""
    if "fork" in multiprocessing.get_all_start_methods():
        multiprocessing.set_start_method("fork", force=True)


def _init_worker(parent_pid: int, notices: tuple[str, ...] = ()) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent(parent_pid)
    _unnamed_locks()
    if notices:  # the render printed them once already; each worker would print them again
        from ..scene.camera import notices_already_said

        notices_already_said(notices)


def _notices_said() -> tuple[str, ...]:
    from ..scene.camera import notices_said

    return notices_said()


class WorkerPool:
    """A ProcessPoolExecutor of spawned workers that die with this process and
    that ``stop()`` ends at once (queued work cancelled, running work killed)."""

    def __init__(self, jobs: int) -> None:
        self._pool = ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                                         initializer=_init_worker, initargs=(os.getpid(), _notices_said()))

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        return self._pool.submit(fn, *args)

    def processes(self) -> list[multiprocessing.process.BaseProcess]:
        return list((getattr(self._pool, "_processes", None) or {}).values())

    def close(self) -> None:
        """Wait for the workers to finish what they run and exit."""
        self._pool.shutdown(wait=True)

    def stop(self) -> None:
        """Cancel the queued work, terminate the workers and wait until they are gone."""
        procs = self.processes()
        manager = getattr(self._pool, "_executor_manager_thread", None)
        self._pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            with contextlib.suppress(OSError, ValueError):
                p.terminate()
        deadline = time.monotonic() + TERMINATE_GRACE_S
        for p in procs:
            p.join(max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                with contextlib.suppress(OSError, ValueError):
                    p.kill()
                p.join(1.0)
        self._pool.shutdown(wait=True)
        # the manager thread is joined: concurrent.futures' exit hook must not wake it through its pipe, which
        # the thread closed on the way out (an "Exception ignored … Bad file descriptor" at the interpreter's exit)
        wakeups = getattr(concurrent.futures.process, "_threads_wakeups", None)
        if manager is not None and wakeups is not None and not manager.is_alive():
            wakeups.pop(manager, None)


class DeferredSignals:
    """While a pool's owner waits on its futures, SIGINT and SIGTERM only note that they came; ``check()``
    then raises them, at a point where no lock of concurrent.futures is held.

    A KeyboardInterrupt raised by the default handler can land inside concurrent.futures' own code (in
    wait(), between taking the futures' locks one by one and releasing them), leaving a future's lock
    held: the pool's manager thread then blocks on it for good, and so does the shutdown that joins it.
    Each signal's previous handler is what ``check()`` calls (Python's default_int_handler raises
    KeyboardInterrupt; the command's SIGTERM handler raises Terminated). A signal whose handler is not a
    Python function (SIG_DFL, SIG_IGN), and any use off the main thread, is left as it is.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.previous: dict[int, Any] = {}
        self.pending: list[tuple[int, Any]] = []

    def __enter__(self) -> "DeferredSignals":
        if threading.current_thread() is threading.main_thread():
            for signum in self.SIGNALS:
                handler = signal.getsignal(signum)
                if callable(handler):
                    self.previous[signum] = handler
                    signal.signal(signum, self._note)
        return self

    def _note(self, signum: int, frame: Any) -> None:
        self.pending.append((signum, frame))

    def check(self) -> None:
        """Raise the first signal that came, through its previous handler (the handlers are restored first)."""
        if self.pending:
            signum, frame = self.pending[0]
            handler = self.previous[signum]
            self._restore()
            handler(signum, frame)

    def _restore(self) -> None:
        for signum, handler in self.previous.items():
            signal.signal(signum, handler)
        self.previous = {}

    def __exit__(self, *exc: Any) -> None:
        self._restore()
