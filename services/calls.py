"""One interceptor around every call: a bound on concurrent work, and a log line.

- At most ``max_calls`` service calls run at once; one more is refused at
  once with RESOURCE_EXHAUSTED. The server's thread pool holds a few threads
  more than that (``HEALTH_THREADS``), so health checks are answered however
  busy or stuck the service calls are; at most one health ``Watch`` stream
  runs at a time, so that watches cannot take those threads either. The
  refusal carries ``ServerBusyError``, which clients retry with backoff like
  UNAVAILABLE.
- Each service call ends with one line on stderr::

      2026-01-02T03:04:05.678+00:00 pointsss bake: /pointsss.rpc.v1.BakeService/Bake from ipv4:10.0.0.7:51234: OK in 12.345 s

  with the outcome OK, CANCELLED (the client went away) or the status code
  the call failed with. Health checks are not logged (orchestrators probe
  every few seconds).
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable, Iterator

import grpc

from ._work import log
from .errors import ERROR_METADATA_KEY, ServerBusyError

HEALTH_PREFIX = "/grpc.health.v1.Health/"
HEALTH_THREADS = 2
MAX_WATCHES = HEALTH_THREADS - 1


class _Gate:
    """Counts calls in flight and refuses those over a limit."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.running = 0
        self._lock = threading.Lock()
        self._idle = threading.Condition(self._lock)

    def enter(self) -> bool:
        with self._lock:
            if self.running >= self.limit:
                return False
            self.running += 1
            return True

    def leave(self) -> None:
        with self._lock:
            self.running -= 1
            self._idle.notify_all()

    def wait_idle(self, timeout: float) -> bool:
        with self._lock:
            return self._idle.wait_for(lambda: self.running == 0, timeout)


def _outcome(context: grpc.ServicerContext, failed: bool, closed: bool = False) -> str:
    """The status a call ended with; ``closed``: gRPC closed a stream whose client went away."""
    code = context.code()
    if code is not None and code != grpc.StatusCode.OK:
        return code.name if isinstance(code, grpc.StatusCode) else str(code)
    if closed:
        return "CANCELLED"
    return "INTERNAL" if failed else "OK"


def _is_result(message: Any) -> bool:
    """Is ``message`` the last one of a pointsss stream (its ``result``)?"""
    try:
        return bool(message is not None and message.HasField("result"))
    except (AttributeError, ValueError):
        return False


class CallInterceptor(grpc.ServerInterceptor):
    def __init__(self, kind: str, max_calls: int) -> None:
        self.kind = kind
        self.calls = _Gate(max(1, int(max_calls)))
        self.watches = _Gate(MAX_WATCHES)

    @property
    def running(self) -> int:
        return self.calls.running

    def intercept_service(self, continuation: Callable[[grpc.HandlerCallDetails], grpc.RpcMethodHandler],
                          details: grpc.HandlerCallDetails) -> grpc.RpcMethodHandler:
        handler = continuation(details)
        if handler is None:
            return handler
        method = details.method
        if method.startswith(HEALTH_PREFIX):
            return self._watch_gate(handler) if handler.response_streaming else handler
        if handler.request_streaming:  # no pointsss call streams requests
            return handler
        if handler.response_streaming:
            return grpc.unary_stream_rpc_method_handler(self._stream(method, handler.unary_stream),
                                                        handler.request_deserializer, handler.response_serializer)
        return grpc.unary_unary_rpc_method_handler(self._unary(method, handler.unary_unary),
                                                   handler.request_deserializer, handler.response_serializer)

    def _busy(self, context: grpc.ServicerContext) -> None:
        context.set_trailing_metadata(((ERROR_METADATA_KEY, ServerBusyError.__name__),))
        context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED,
                      f"the {self.kind} service is busy: {self.calls.limit} calls are running, the most it "
                      "takes at once (--threads): retry later or send the call to another server")

    def _log(self, method: str, context: grpc.ServicerContext, t0: float, failed: bool,
             closed: bool = False) -> None:
        log(f"{method} from {context.peer()}: {_outcome(context, failed, closed)} in "
            f"{time.monotonic() - t0:.3f} s", kind=self.kind)

    def _unary(self, method: str, behaviour: Callable[[Any, grpc.ServicerContext], Any]) -> Callable[..., Any]:
        def call(request: Any, context: grpc.ServicerContext) -> Any:
            t0 = time.monotonic()
            failed = True
            try:
                if not self.calls.enter():
                    self._busy(context)
                try:
                    reply = behaviour(request, context)
                finally:
                    self.calls.leave()
                failed = False
                return reply
            finally:
                self._log(method, context, t0, failed)

        return call

    def _stream(self, method: str, behaviour: Callable[[Any, grpc.ServicerContext], Iterator[Any]]
                ) -> Callable[..., Iterator[Any]]:
        def call(request: Any, context: grpc.ServicerContext) -> Iterator[Any]:
            t0 = time.monotonic()
            failed, closed, last = True, False, None
            try:
                if not self.calls.enter():
                    self._busy(context)
                try:
                    for last in behaviour(request, context):
                        yield last
                finally:
                    self.calls.leave()
                failed = False
            except GeneratorExit:
                # gRPC closed the stream: the client went away, before or after taking the result
                failed = closed = not _is_result(last)
                raise
            finally:
                self._log(method, context, t0, failed, closed)

        return call

    def _watch_gate(self, handler: grpc.RpcMethodHandler) -> grpc.RpcMethodHandler:
        behaviour = handler.unary_stream

        def watch(request: Any, context: grpc.ServicerContext) -> Iterator[Any]:
            if not self.watches.enter():
                context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED,
                              "another health Watch is running: use Check, or one Watch at a time")
            try:
                yield from behaviour(request, context)
            finally:
                self.watches.leave()

        return grpc.unary_stream_rpc_method_handler(watch, handler.request_deserializer, handler.response_serializer)
