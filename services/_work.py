"""Running in-process work for a call, and cancelling it when the caller goes.

The work runs in its own thread; the call's thread waits for it, forwards its
progress, and watches the call. When the client disconnects or cancels, the
cancel flag is set and the work's progress callback raises ``Cancelled`` at
its next check, between chunks of work.
"""

from __future__ import annotations

import datetime
import inspect
import queue
import sys
import threading
from typing import Any, Callable, Iterator

import grpc

POLL_S = 0.05
_LOG_LOCK = threading.Lock()


def log(line: str, kind: str = "service") -> None:
    """One line on stderr, stamped with the time (ISO 8601, UTC, milliseconds)."""
    stamp = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="milliseconds")
    with _LOG_LOCK:  # lines of calls ending together do not mix
        sys.stderr.write(f"{stamp} pointsss {kind}: {line}\n")
        sys.stderr.flush()


class Cancelled(Exception):
    """Raised inside the work when its caller has gone."""


def accepts(func: Callable[..., Any], name: str) -> bool:
    try:
        params = inspect.signature(func).parameters
    except (TypeError, ValueError):
        return False
    return name in params or any(p.kind is p.VAR_KEYWORD for p in params.values())


def filter_kwargs(func: Callable[..., Any], kwargs: dict[str, Any]) -> dict[str, Any]:
    """The keyword arguments ``func`` takes; unknown ones are refused clearly."""
    from pointsss.errors import InputError

    try:
        params = inspect.signature(func).parameters
    except (TypeError, ValueError):
        return kwargs
    if any(p.kind is p.VAR_KEYWORD for p in params.values()):
        return kwargs
    unknown = sorted(set(kwargs) - set(params))
    if unknown:
        raise InputError(f"unknown setting(s) {', '.join(unknown)} for {func.__module__}.{func.__name__}: "
                         f"known are {', '.join(sorted(params))}")
    return kwargs


class Job:
    """One call's work in a thread, with progress events and cancellation."""

    def __init__(self, context: grpc.ServicerContext, what: str = "call") -> None:
        self.context = context
        self.what = what
        self.cancel = threading.Event()
        self.events: "queue.Queue[tuple[str, Any]]" = queue.Queue()
        context.add_callback(self.cancel.set)

    def progress(self, *args: Any, **kwargs: Any) -> None:
        """Progress callback handed to the in-process function.

        Accepts ``(phase, done, total)``, ``(phase, fraction, message)`` or a
        single fraction; raises ``Cancelled`` once the caller has gone.
        """
        if self.cancel.is_set():
            raise Cancelled("the client cancelled the call")
        phase, fraction, message = "", 0.0, ""
        values = list(args)
        if values and isinstance(values[0], str):
            phase = values.pop(0)
        numbers = [float(v) for v in values if isinstance(v, (int, float))]
        if len(numbers) >= 2:  # (phase, done, total)
            fraction = numbers[0] / numbers[1] if numbers[1] > 0 else 1.0
            message = f"{phase} {numbers[0]:g}/{numbers[1]:g}"
        elif numbers:
            fraction = numbers[0]
        texts = [v for v in values if isinstance(v, str)]
        if texts:
            message = texts[0]
        phase = str(kwargs.get("phase", phase))
        fraction = float(kwargs.get("fraction", fraction) or 0.0)
        message = str(kwargs.get("message", message) or "")
        self.events.put(("progress", (phase, fraction, message)))

    def run(self, func: Callable[[], Any]) -> Iterator[tuple[str, Any]]:
        """Yield ("progress", (phase, fraction, message)) events, then ("result", value).

        Raises what ``func`` raised; returns early (after setting the cancel
        flag) when the caller has gone.
        """
        def target() -> None:
            try:
                self.events.put(("result", func()))
            except BaseException as err:  # noqa: BLE001 - handed to the call's thread
                self.events.put(("error", err))

        delivered = False
        thread = threading.Thread(target=target, name="pointsss-call", daemon=True)
        thread.start()
        try:
            while True:
                if not self.context.is_active():
                    self._stopped(thread)
                    return
                try:
                    kind, value = self.events.get(timeout=POLL_S)
                except queue.Empty:
                    continue
                if kind == "error":
                    # the work may wrap our Cancelled in its own error: the flag tells
                    if isinstance(value, Cancelled) or self.cancel.is_set():
                        self._stopped(thread)
                        return
                    raise value
                if kind == "result":
                    delivered = True
                yield kind, value
                if kind == "result":
                    return
        except GeneratorExit:  # closed early: the client cancelled, or the caller took the result
            if not delivered:
                self._stopped(thread)
            raise

    def _stopped(self, thread: threading.Thread) -> None:
        self.cancel.set()
        thread.join()  # the work stops at its next progress check
        log(f"{self.what}: cancelled by the client")
