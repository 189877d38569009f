"""``pointsss inspect CLOUD [--json]``: what a cloud store holds, and whether it is intact.

``pointsss inspect SHOT.usd [--frame F] [--json]``: what pointsss understands of a shot: every
light and material with the inputs it reads, the ones it defaults and the ones it ignores (and why).
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Any

from pointsss import limits

USD_SUFFIXES = (".usd", ".usda", ".usdc", ".usdz")


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "inspect",
        help="print a cloud store's manifest, groups, bounds, bytes per attribute and integrity",
        description="Print the manifest of the cloud store CLOUD, its points per scatter group, its bounds, the "
                    "bytes on disk of each attribute and the result of a full integrity check (every file's size "
                    "and CRC32C, every chunk's checksum). Exits non-zero when the store is damaged. Given a USD "
                    "shot instead (.usd, .usda, .usdc, .usdz), list every light and material of the shot at "
                    "--frame with the inputs pointsss reads, the ones it defaults and the ones it ignores (and why).",
    )
    p.add_argument("cloud", metavar="CLOUD", help="cloud store directory, or a USD shot")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of tables")
    p.add_argument("--frame", type=limits.arg("frame"), default=None,
                   help="for a USD shot: the frame (USD time code) to read it at (default: the stage's start time "
                        "code, else the default time)")
    p.set_defaults(func=run)
    return p


def describe(path: str) -> dict[str, Any]:
    """The inspection of a cloud store as a JSON-able dict."""
    import numpy as np

    from pointsss.cloud.store import open_cloud

    store = open_cloud(path, strict=False)
    m = store.manifest
    n = int(m["counts"]["points"])
    b = store.chunk_bounds
    bounds = [b[:, 0].min(axis=0).tolist(), b[:, 1].max(axis=0).tolist()] if len(b) else None
    arrays = {name: {"bytes": a["bytes"], "bytes_per_point": a["bytes"] / n if n else 0.0,
                     "encoding": a["encoding"], "dtype": a["dtype"], "shape": a["shape"]}
              for name, a in sorted(m["store"]["arrays"].items())}
    tree = sum(a["bytes"] for k, a in m["store"]["arrays"].items() if k.startswith(("node_", "top_")))
    problems = store.check()
    groups = [{"id": g["id"], "name": g["name"], "count": g["count"], "area": g.get("area"),
               "prims": g["prims"], "profile": (g.get("profile") or {}).get("kind") or (g.get("material") or {}).get("profile_kind")}
              for g in m["groups"]]
    disk = int(m["store"]["bytes_on_disk"])
    return {
        "path": str(path), "id": m["id"], "schema": m["schema"], "created": m["created"],
        "stage": m["stage"]["path"], "stage_hash": m["stage"]["hash"], "frame": m["frame"],
        "stage_inputs": [{k: e[k] for k in ("kind", "path", "file", "prim", "hash")} for e in m["stage"].get("inputs", [])],
        "time_code": m["time_code"], "meters_per_unit": m["units"]["meters_per_unit"],
        "codec": m["store"]["codec"], "software": m["software"], "settings": m["settings"],
        "counts": m["counts"], "groups": groups, "bounds": bounds,
        "bytes_on_disk": disk, "bytes_per_point": disk / n if n else 0.0,
        "tree_bytes_per_point": tree / n if n else 0.0, "arrays": arrays,
        "timings": m.get("timings", {}),
        "integrity": {"ok": not problems, "problems": problems,
                      "files_checked": len(m["store"]["files"])},
        "origin": np.asarray(store.origin).tolist(),
        # the whole manifest, less the per-file checksum list (its count is under integrity)
        "manifest": {**m, "store": {k: v for k, v in m["store"].items() if k != "files"}},
    }


def describe_shot(path: str, frame: float | None = None) -> dict[str, Any]:
    """What pointsss understands of the shot at ``path`` at ``frame``: its lights and materials."""
    from pointsss.scene import open_stage
    from pointsss.scene.understood import understood_shot

    stage = open_stage(path)
    if frame is None and stage.HasAuthoredTimeCodeRange():
        frame = float(stage.GetStartTimeCode())
    info = understood_shot(stage, frame)
    return {"stage": str(path), "frame": frame, **info}


def _print_understood(info: dict[str, Any]) -> None:
    """One small table per light and per material: each input, what was done with it, and its value or why."""
    from rich.console import Console
    from rich.table import Table

    con = Console()
    frame = "default time" if info["frame"] is None else f"frame {info['frame']:g}"
    con.print(f"what pointsss understands of {info['stage']} at {frame}")
    for what in ("lights", "materials"):
        for r in info[what]:
            kind = r.get("kind") if what == "lights" else (r.get("form", "") + ("" if r["subsurface"] else
                                                                                 ", no subsurface"))
            t = Table(title=f"{what[:-1]} {r['prim']} ({kind})", title_justify="left")
            for col in ("input", "taken as", "value, or why"):
                t.add_column(col, overflow="fold")
            note = r.get("error") or r.get("skipped") or r.get("why_no_subsurface")
            if note:
                t.add_row("", "error" if r.get("error") else "skipped" if r.get("skipped") else "occluder", note)
            for status in ("read", "defaulted"):
                for k, v in sorted(r[status].items()):
                    t.add_row(k, status, json.dumps(v)[:120])
            for i in r["ignored"]:
                t.add_row(i["input"], "ignored", i["why"])
            con.print(t)


def run(args: argparse.Namespace) -> int:
    from pointsss.errors import CloudError

    if str(args.cloud).lower().endswith(USD_SUFFIXES) and not os.path.isdir(args.cloud):
        shot = describe_shot(args.cloud, args.frame)
        if args.json:
            print(json.dumps(shot, indent=2, sort_keys=True))
        else:
            _print_understood(shot)
        return 0
    info = describe(args.cloud)
    if args.json:
        print(json.dumps(info, indent=2, sort_keys=True))
    else:
        from rich.console import Console
        from rich.table import Table

        con = Console()
        t = Table(title=f"cloud {args.cloud}", show_header=False)
        t.add_column("")
        t.add_column("")
        for k in ("id", "stage", "stage_hash", "frame", "time_code", "meters_per_unit", "codec", "created"):
            t.add_row(k, str(info[k]))
        if info["stage_inputs"]:  # the maps the stage hash covers besides its layers
            t.add_row("stage files", "\n".join(f"{e['kind']}: {e['path'] or e['file'] + ' (missing)'}"
                                                for e in info["stage_inputs"]))
        c = info["counts"]
        t.add_row("points", f"{c['points']:,} in {c['chunks']:,} chunks of {c['chunk_size']} (leaf {c['leaf_size']})")
        if info["bounds"]:
            lo, hi = info["bounds"]
            t.add_row("bounds", f"({', '.join(f'{v:.4g}' for v in lo)}) – ({', '.join(f'{v:.4g}' for v in hi)})")
        t.add_row("settings", ", ".join(f"{k}={v}" for k, v in sorted(info["settings"].items())
                                        if not isinstance(v, (dict, list)) or v))
        t.add_row("software", ", ".join(f"{k} {v}" for k, v in sorted(info["software"].items())))
        con.print(t)
        g = Table(title="groups")
        for col in ("id", "name", "points", "area", "profile", "prims"):
            g.add_column(col, justify="right" if col in ("id", "points", "area") else "left")
        for grp in info["groups"]:
            g.add_row(str(grp["id"]), grp["name"], f"{grp['count']:,}",
                      "" if grp["area"] is None else f"{grp['area']:.4g}", str(grp["profile"] or ""),
                      ", ".join(grp["prims"][:3]) + (f" (+{len(grp['prims']) - 3})" if len(grp["prims"]) > 3 else ""))
        con.print(g)
        a = Table(title=f"bytes on disk: {info['bytes_on_disk']:,} ({info['bytes_per_point']:.2f} B/point, "
                        f"tree {info['tree_bytes_per_point']:.2f} B/point)")
        for col in ("array", "encoding", "dtype", "bytes", "B/point"):
            a.add_column(col, justify="right" if col in ("bytes", "B/point") else "left")
        for name, s in info["arrays"].items():
            a.add_row(name, s["encoding"], s["dtype"], f"{s['bytes']:,}", f"{s['bytes_per_point']:.3f}")
        con.print(a)
        integ = info["integrity"]
        con.print(f"integrity: {'ok' if integ['ok'] else 'DAMAGED'} ({integ['files_checked']} files checked)"
                  + "".join(f"\n  {p}" for p in integ["problems"]))
    if not info["integrity"]["ok"]:
        frame = info["frame"]
        raise CloudError(f"{info['integrity']['problems'][0]}: re-run the bake for frame "
                         f"{int(frame) if float(frame).is_integer() else frame}")
    return 0
