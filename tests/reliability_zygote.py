"""A fork server for the crash-consistency tests: run a pointsss task in a
forked child and SIGKILL it after a given delay.

Started as ``python tests/reliability_zygote.py``. It imports pointsss once
(so that a task starts in milliseconds, not the seconds an interpreter and
usd-core take), then reads one JSON request per line on stdin::

    {"op": "bake" | "evaluate" | "assemble" | "task", "kwargs": {...}, "kill_after": 0.12 | null}

For each it forks a child that runs the task and exits 0 (1 on a pointsss
error, printed to stderr, 2 on anything else). The zygote sends the child
SIGKILL after ``kill_after`` seconds if it is still running, and answers one
JSON line: ``{"killed": bool, "rc": int, "elapsed": float, "signal": int}``.
``task`` runs ``python -m pointsss.farm.task`` in-process with
``kwargs["argv"]`` and exits with its code.

The zygote itself never runs a task, so it stays single-threaded and forking
it is safe.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
import traceback


def _run(op: str, kwargs: dict) -> None:
    import pointsss
    from pointsss.evaluate import assemble, evaluate_tile

    if op == "bake":
        pointsss.bake(**kwargs)
    elif op == "evaluate":
        kwargs = dict(kwargs)
        kwargs["tiles"] = tuple(kwargs["tiles"])
        if "resolution" in kwargs:
            kwargs["resolution"] = tuple(kwargs["resolution"])
        evaluate_tile(**kwargs)
    elif op == "assemble":
        assemble(**kwargs)
    elif op == "task":  # a farm task, exactly as the job runs it
        from pointsss.farm.task import main as task_main

        code = task_main(kwargs["argv"])
        if code:
            sys.stderr.flush()
            os._exit(code)
    else:
        raise ValueError(f"unknown op {op!r}")


def _child(op: str, kwargs: dict) -> None:
    from pointsss.errors import PointsssError

    # stdout carries the zygote's answers: the task's own output goes to stderr
    sys.stdout.flush()
    os.dup2(2, 1)
    sys.stdout = sys.stderr

    code = 0
    try:
        _run(op, kwargs)
    except PointsssError as err:
        print(f"pointsss error: {err}", file=sys.stderr, flush=True)
        code = 1
    except BaseException:  # noqa: BLE001 - reported to the test
        traceback.print_exc()
        code = 2
    sys.stderr.flush()
    os._exit(code)


def main() -> int:
    import pointsss  # noqa: F401 - preloaded for the children
    import pointsss.evaluate  # noqa: F401
    import pointsss.cloud.store  # noqa: F401
    import zarr  # noqa: F401
    import zarr.codecs  # noqa: F401
    import OpenImageIO  # noqa: F401

    print(json.dumps({"ready": True, "pid": os.getpid()}), flush=True)
    for line in sys.stdin:
        if not line.strip():
            continue
        req = json.loads(line)
        t0 = time.monotonic()
        pid = os.fork()
        if pid == 0:
            _child(req["op"], req["kwargs"])
        kill_after = req.get("kill_after")
        killed = False
        status = None
        if kill_after is not None:
            deadline = t0 + float(kill_after)
            while True:
                done, status = os.waitpid(pid, os.WNOHANG)
                if done:
                    break
                now = time.monotonic()
                if now >= deadline:
                    os.kill(pid, signal.SIGKILL)
                    killed = True
                    break
                time.sleep(min(0.002, deadline - now))
        if status is None or killed:
            _, status = os.waitpid(pid, 0)
        elapsed = time.monotonic() - t0
        sig = os.WTERMSIG(status) if os.WIFSIGNALED(status) else 0
        rc = os.WEXITSTATUS(status) if os.WIFEXITED(status) else -sig
        # a kill that arrived after the child had exited is no kill
        killed = killed and sig == signal.SIGKILL
        print(json.dumps({"killed": killed, "rc": rc, "elapsed": elapsed, "signal": sig}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
