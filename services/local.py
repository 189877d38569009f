"""Start pointsss servers as local subprocesses (for pipelines, tests, benchmarks).

``spawn("evaluate", roots=[dir])`` runs ``python -m pointsss.cli serve
evaluate --port 0`` and returns once the server has printed its address and
answers health checks as SERVING.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
import time
from typing import Sequence

from pointsss.errors import OutputError

_LISTENING = re.compile(r"listening on (\S+):(\d+) ")


class LocalServer:
    def __init__(self, process: subprocess.Popen[str], host: str, port: int, log: list[str],
                 reader: threading.Thread | None = None) -> None:
        self.process = process
        self.reader = reader
        self.host = host
        self.port = port
        self.log = log

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}" if self.host in ("0.0.0.0", "[::]", "::") else f"{self.host}:{self.port}"

    def kill(self) -> None:
        """SIGKILL: the server dies at once, as a crashed machine would."""
        if self.process.poll() is None:
            self.process.kill()
        self.process.wait(timeout=30)
        self._close()

    def _close(self) -> None:
        if self.reader is not None:
            self.reader.join(timeout=10)
        if self.process.stdout is not None:
            self.process.stdout.close()

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=15)
        self._close()

    def __enter__(self) -> "LocalServer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def spawn(kind: str, *, roots: Sequence[str | os.PathLike[str]] = (), token: str | None = None,
          args: Sequence[str] = (), env: dict[str, str] | None = None, timeout_s: float = 60.0,
          tls_ca: str | None = None) -> LocalServer:
    """Start ``pointsss serve KIND`` on a free loopback port and wait until it is SERVING.

    ``tls_ca``: the CA to check a TLS server's certificate with (pass
    ``--tls-cert``/``--tls-key`` in ``args``)."""
    from .healthcheck import check

    cmd = [sys.executable, "-m", "pointsss.cli", "serve", kind, "--port", "0"]
    for root in roots:
        cmd += ["--root", os.fspath(root)]
    cmd += list(args)
    full_env = dict(os.environ if env is None else env)
    full_env.pop("POINTSSS_TOKEN", None)
    if token:
        full_env["POINTSSS_TOKEN"] = token
    full_env["PYTHONUNBUFFERED"] = "1"
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=full_env)
    log: list[str] = []
    found: dict[str, object] = {}
    ready = threading.Event()

    def reader() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            log.append(line.rstrip("\n"))
            m = _LISTENING.search(line)
            if m and not ready.is_set():
                found["host"], found["port"] = m.group(1), int(m.group(2))
                ready.set()
        ready.set()

    thread = threading.Thread(target=reader, daemon=True)
    thread.start()
    if not ready.wait(timeout_s) or "port" not in found:
        proc.kill()
        proc.wait()
        thread.join(timeout=10)
        if proc.stdout is not None:
            proc.stdout.close()
        raise OutputError(f"pointsss serve {kind} did not start: {' | '.join(log[-5:]) or 'no output'}")
    server = LocalServer(proc, str(found["host"]), int(found["port"]), log, thread)  # type: ignore[arg-type]
    deadline = time.monotonic() + timeout_s
    while not check(server.address, timeout_s=2.0, tls_ca=tls_ca):
        if proc.poll() is not None or time.monotonic() > deadline:
            server.kill()
            raise OutputError(f"pointsss serve {kind} is not SERVING: {' | '.join(log[-5:])}")
        time.sleep(0.05)
    return server
