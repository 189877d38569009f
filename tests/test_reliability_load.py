"""The services under load on loopback: 8 concurrent clients × 200
EvaluatePoints calls (two rounds of 100) with 2 concurrent bakes per round,
against real `pointsss serve` processes. Every answer is checked against the
in-process Integrator; none may be lost, answered twice or crossed, and the
evaluate server's memory must not grow from one round to the next.

The figures (throughput, latency) come from bench/bench_load.py, which runs
the same driver; this test asserts correctness only.
"""

from __future__ import annotations

from pathlib import Path

import psutil

from script_module import load_script

from pointsss.services.local import spawn

CLIENTS, CALLS_PER_ROUND, ROUNDS, POINTS, BAKES = 8, 100, 2, 64, 2


def _driver():
    return load_script(Path(__file__).resolve().parents[1] / "bench" / "bench_load.py", "pointsss_bench_load")


def test_eight_clients_and_two_bakes_nothing_lost_twice_or_crossed_and_memory_flat(tmp_path):
    load = _driver()
    prep = load.prepare(tmp_path)
    with spawn("evaluate", roots=[tmp_path]) as ev, spawn("bake", roots=[tmp_path]) as bk:
        from pointsss.services.client import EvaluateClient

        with EvaluateClient(ev.address, token="") as warm:
            warm.evaluate_points(str(prep["cloud"]), *load.call_points(-1, POINTS))
        rss_warm = psutil.Process(ev.process.pid).memory_info().rss
        res = load.LoadResult()
        for r in range(ROUNDS):
            load.run_load(ev.address, bk.address, prep, clients=CLIENTS, calls=CALLS_PER_ROUND, points=POINTS,
                          bakes=BAKES, out=tmp_path, server_pid=ev.process.pid,
                          call_offset=r * CLIENTS * CALLS_PER_ROUND, result=res)
        assert ev.process.poll() is None and bk.process.poll() is None
    assert res.errors == []
    assert res.calls == CLIENTS * CALLS_PER_ROUND * ROUNDS == 1600
    assert res.missing == [] and res.duplicate == [] and res.wrong == []
    assert res.answered == res.calls and len(res.latencies_s) == res.calls
    # bakes under load: all complete, verified, and the same cloud
    assert len(res.bakes) == BAKES * ROUNDS
    assert len({b["manifest_id"] for b in res.bakes}) == 1
    # memory: the second round costs no more than the first (no growth per call)
    first, second = res.rss_bytes
    assert second <= first + 16 * 2**20, (rss_warm, first, second)
    assert second <= rss_warm + 128 * 2**20, (rss_warm, first, second)
