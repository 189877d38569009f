"""Writes the mc profile's vendored table (python/pointsss/data/mc_profile_eta1.json) from our own random walk.

    python tools/make_mc_profile_table.py [--eta 1] [--seed 20261215] [--threads 0] [--out PATH]

The table depends on the seed alone (per-photon random streams, integer tallies), not on the thread count:
re-running this command reproduces the file byte for byte. It prints the command, the machine and each
node's photons, total reflectance and cost.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

from pointsss import mc_table

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--eta", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=mc_table.DEFAULT_SEED)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    out = args.out or REPO / "python" / "pointsss" / "data" / f"mc_profile_eta{args.eta:g}.json"
    print("# command: python tools/make_mc_profile_table.py " + " ".join(sys.argv[1:] if argv is None else argv))
    print(f"# machine: {platform.machine()} {platform.processor() or ''} {os.cpu_count()} cpus, "
          f"threads {args.threads or os.cpu_count()}")
    t0 = time.perf_counter()
    record = mc_table.make_table(eta=args.eta, seed=args.seed, threads=args.threads, log=print)
    record["command"] = f"python tools/make_mc_profile_table.py --eta {args.eta:g} --seed {args.seed}"
    text = json.dumps(record, indent=None, separators=(",", ":")) + "\n"
    tmp = out.with_suffix(".tmp")
    tmp.write_text(text)
    os.replace(tmp, out)
    photons = sum(n["photons"] for n in record["nodes"])
    collisions = sum(n["collisions"] for n in record["nodes"])
    print(f"# {len(record['nodes'])} albedos x {len(record['radii_log_mfp'])} radii, {photons:.3e} photons, "
          f"{collisions:.3e} collisions, {time.perf_counter() - t0:.1f} s; {len(text)} bytes -> {out.name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
