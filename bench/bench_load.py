#!/usr/bin/env python3
"""The services under load, on loopback: concurrent EvaluatePoints clients plus
concurrent bakes against real `pointsss serve` processes.

    .venv/bin/python bench/bench_load.py [--clients 8] [--calls 200] [--points 64] [--bakes 2] [--rounds 2]

Each call sends its own shading points (seeded by the call's id) and its
answer is checked against the in-process Integrator on the same cloud, so a
lost, duplicated or crossed answer is caught. Prints throughput, latency
(p50, p90, p99, max), the evaluate server's RSS after each round, the bakes'
times, the machine and the command. tests/test_reliability_load.py runs the
same driver (``run_load``) and asserts its correctness figures.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # also when a test loads this file by path
from _machine import machine  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))




def call_points(call_id: int, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The shading points of call ``call_id``: on the unit plane z = 0, with an
    irradiance that differs per call, so every answer is distinct."""
    rng = np.random.default_rng(1_000_003 + call_id)
    pos = np.zeros((m, 3))
    pos[:, :2] = rng.uniform(-0.8, 0.8, (m, 2))
    nrm = np.tile(np.float32([0, 0, 1]), (m, 1))
    irr = np.full((m, 3), 0.5 + (call_id % 997) / 100.0, np.float32)
    return pos, nrm, irr


@dataclass
class LoadResult:
    calls: int = 0
    answered: int = 0
    wrong: list[int] = field(default_factory=list)
    duplicate: list[int] = field(default_factory=list)
    missing: list[int] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    latencies_s: list[float] = field(default_factory=list)
    wall_s: float = 0.0
    rss_bytes: list[int] = field(default_factory=list)
    bakes: list[dict[str, Any]] = field(default_factory=list)

    def percentile(self, q: float) -> float:
        return float(np.percentile(self.latencies_s, q)) if self.latencies_s else float("nan")

    @property
    def throughput(self) -> float:
        return self.answered / self.wall_s if self.wall_s > 0 else 0.0


def prepare(base: Path, spacing: float = 0.1) -> dict[str, Any]:
    """A lit plane stage and its baked cloud under ``base``; the reference integrator."""
    import pointsss
    from pointsss import Integrator, profile_from_dict
    from pointsss.cloud.store import open_cloud
    from scenes import make_plane_stage

    stage = make_plane_stage(base / "plane.usda", size=2.0)
    cloud_dir = base / "cloud"
    pointsss.bake(stage, 1, cloud_dir, spacing=spacing, seed=1, camera="/World/Camera")
    store = open_cloud(cloud_dir)
    groups = store.manifest["groups"]
    integ = Integrator(store.load(), profile_from_dict(groups[0]["profile"]))
    return {"stage": stage, "cloud": cloud_dir, "integrator": integ}


def run_load(evaluate_addr: str, bake_addr: str | None, prep: dict[str, Any], *, clients: int = 8,
             calls: int = 200, points: int = 64, bakes: int = 2, out: Path | None = None,
             server_pid: int | None = None, call_offset: int = 0, result: LoadResult | None = None) -> LoadResult:
    """One round: ``clients`` threads × ``calls`` EvaluatePoints, with ``bakes``
    bakes running beside them on ``bake_addr``. Checks every answer."""
    import psutil

    from pointsss.cloud.store import open_cloud
    from pointsss.services.client import BakeClient, EvaluateClient

    res = result or LoadResult()
    integ = prep["integrator"]
    answers: dict[int, int] = {}
    lock = threading.Lock()
    ids = [[call_offset + c * calls + i for i in range(calls)] for c in range(clients)]
    res.calls += clients * calls

    def client_loop(my_ids: list[int]) -> None:
        with EvaluateClient(evaluate_addr, token="", retries=0, timeout_s=120) as client:
            for cid in my_ids:
                pos, nrm, irr = call_points(cid, points)
                t0 = time.perf_counter()
                try:
                    got = client.evaluate_points(str(prep["cloud"]), pos, nrm, irr)
                except Exception as err:  # noqa: BLE001 - counted
                    with lock:
                        res.errors.append(f"call {cid}: {type(err).__name__}: {err}")
                    continue
                dt = time.perf_counter() - t0
                want = integ.exitance(pos, nrm, irr)
                with lock:
                    res.latencies_s.append(dt)
                    answers[cid] = answers.get(cid, 0) + 1
                    if not np.allclose(got, want, rtol=1e-6, atol=0.0):
                        res.wrong.append(cid)

    def bake_loop(i: int) -> None:
        assert out is not None and bake_addr is not None
        target = out / f"bake{call_offset}_{i}"
        t0 = time.perf_counter()
        try:
            with BakeClient(bake_addr, token="", retries=0, timeout_s=600) as client:
                r = client.bake(prep["stage"], 1, target, spacing=0.05, seed=7, camera="/World/Camera")
            store = open_cloud(target)
            store.verify()
            res.bakes.append({"seconds": time.perf_counter() - t0, "manifest_id": r.manifest_id,
                              "points": store.n_points})
        except Exception as err:  # noqa: BLE001 - counted
            with lock:
                res.errors.append(f"bake {i}: {type(err).__name__}: {err}")

    threads = [threading.Thread(target=client_loop, args=(my,)) for my in ids]
    if bake_addr is not None:
        threads += [threading.Thread(target=bake_loop, args=(i,)) for i in range(bakes)]
    t0 = time.perf_counter()
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    res.wall_s += time.perf_counter() - t0
    for my in ids:
        for cid in my:
            n = answers.get(cid, 0)
            if n == 0:
                res.missing.append(cid)
            elif n > 1:
                res.duplicate.append(cid)
    res.answered += sum(answers.values())
    if server_pid is not None:
        res.rss_bytes.append(int(psutil.Process(server_pid).memory_info().rss))
    return res


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--calls", type=int, default=200, help="EvaluatePoints calls per client per round")
    parser.add_argument("--points", type=int, default=64, help="shading points per call")
    parser.add_argument("--bakes", type=int, default=2, help="concurrent bakes per round")
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()

    import psutil

    from pointsss.services.local import spawn

    base = Path(tempfile.mkdtemp(prefix="pointsss-bench-load-"))
    try:
        prep = prepare(base)
        with spawn("evaluate", roots=[base]) as ev, spawn("bake", roots=[base]) as bk:
            from pointsss.services.client import EvaluateClient

            with EvaluateClient(ev.address, token="") as warm:  # cloud cache and connections
                warm.evaluate_points(str(prep["cloud"]), *call_points(-1, args.points))
            rss0 = psutil.Process(ev.process.pid).memory_info().rss
            res = LoadResult()
            per_round = []
            for r in range(args.rounds):
                before = len(res.latencies_s), res.wall_s
                run_load(ev.address, bk.address, prep, clients=args.clients, calls=args.calls, points=args.points,
                         bakes=args.bakes, out=base, server_pid=ev.process.pid,
                         call_offset=r * args.clients * args.calls, result=res)
                n = len(res.latencies_s) - before[0]
                per_round.append(n / (res.wall_s - before[1]))
        print(f"machine: {machine()}")
        print(f"command: {' '.join([Path(sys.executable).name, *sys.argv])}")
        print(f"load: {args.rounds} rounds x {args.clients} clients x {args.calls} EvaluatePoints calls of "
              f"{args.points} points, plus {args.bakes} concurrent bakes per round")
        print(f"calls: {res.calls} sent, {res.answered} answered, {len(res.wrong)} wrong, {len(res.duplicate)} "
              f"answered twice, {len(res.missing)} lost, {len(res.errors)} errors")
        rates = np.array(per_round)
        print(f"throughput: {res.throughput:.0f} calls/s overall ({rates.mean():.0f} ± {rates.std():.0f} per round), "
              f"{res.throughput * args.points:.0f} shading points/s")
        print("latency: p50 {:.1f} ms, p90 {:.1f} ms, p99 {:.1f} ms, max {:.1f} ms".format(
            *(1e3 * res.percentile(q) for q in (50, 90, 99)), 1e3 * max(res.latencies_s)))
        print(f"evaluate server RSS: {rss0 / 2**20:.0f} MB after warm-up, "
              + ", ".join(f"{b / 2**20:.0f} MB" for b in res.rss_bytes) + " after each round")
        if res.bakes:
            secs = np.array([b["seconds"] for b in res.bakes])
            ids = {b["manifest_id"] for b in res.bakes}
            print(f"bakes: {len(res.bakes)} of {res.bakes[0]['points']} points, {secs.mean():.2f} ± {secs.std():.2f} s "
                  f"each under load, {len(ids)} distinct manifest id(s)")
        for e in res.errors[:5]:
            print("error:", e)
        return 0 if not (res.wrong or res.duplicate or res.missing or res.errors) else 1
    finally:
        shutil.rmtree(base, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
