"""The per-shot report: one row per frame plus totals, from Stats.1 records.

The columns follow the table of Langlands & Mertens ("Noise-free BSSRDF
rendering on the cheap"): samples, size in memory, size on disk, time for
point sampling, time for rendering, total. A row is built from the records a
frame left behind (``*.stats.json`` anywhere under the directory):

- samples, memory (cloud structures in memory) and disk come from the bake;
- point sampling is the bake's wall time over all its phases;
- rendering is the wall time of every tile plus the assembly, summed (what a
  farm bills for the frame, not the elapsed time of parallel tiles);
- total = point sampling + rendering.

Units: M points (10^6 samples), MB (10^6 bytes), s (wall seconds).

A report is a plain dict ("Report.1", see ``build_report``), so that every
format (table, json, csv, md, html) renders the same numbers. When the
directory holds a ``report.json`` from an earlier run, the report shows what
changed per frame since then.
"""

from __future__ import annotations

import base64
import csv
import datetime as _dt
import hashlib
import html
import io
import json
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from ..atomic import TMP_PREFIX, write_bytes_atomic
from ..errors import CloudError, InputError, NotFoundError
from ..outputs import REPORT
from .record import load_stats

REPORT_SCHEMA = "Report.1"
REPORT_JSON = "report.json"
REPORT_HTML = "report.html"
STATS_SUFFIX = ".stats.json"
FORMATS = ("table", "json", "csv", "html", "md")

MEGA = 1e6  # M points and MB are decimal: 10^6 samples, 10^6 bytes


@dataclass(frozen=True)
class Column:
    key: str  # field of a row in the report dict
    header: str
    unit: str  # the unit the number is shown in
    scale: float  # shown value = raw value * scale

    def value(self, row: dict[str, Any]) -> float | None:
        raw = row.get(self.key)
        return None if raw is None else float(raw) * self.scale

    @property
    def title(self) -> str:
        return f"{self.header} ({self.unit})"


# The published columns first, then what a supervisor also asks about.
COLUMNS: tuple[Column, ...] = (
    Column("samples", "Samples", "M points", 1 / MEGA),
    Column("memory_bytes", "Memory", "MB", 1 / MEGA),
    Column("disk_bytes", "Disk", "MB", 1 / MEGA),
    Column("sampling_s", "Point sampling", "s", 1.0),
    Column("rendering_s", "Rendering", "s", 1.0),
    Column("total_s", "Total", "s", 1.0),
    Column("peak_rss_bytes", "Peak RSS", "MB", 1 / MEGA),
    Column("shading_points", "Shading points", "M points", 1 / MEGA),
    Column("nodes_per_point", "Nodes/point", "nodes", 1.0),
)
COLUMN_BY_KEY = {c.key: c for c in COLUMNS}

# How each column adds up in the totals row: memory figures are peaks, not sums.
_TOTAL_RULE = {"memory_bytes": max, "peak_rss_bytes": max}

BAKE_PHASES = ("sampling", "lighting", "store_write")


# --------------------------------------------------------------------------- collect


def find_stats_files(root: str | os.PathLike[str]) -> list[Path]:
    """Every ``*.stats.json`` under ``root`` (recursively), temporaries skipped, sorted."""
    base = Path(root)
    if not base.exists():
        raise NotFoundError(f"report directory {base} does not exist: give the --out directory of a render or the job directory of a submit")
    if not base.is_dir():
        raise InputError(f"{base} is not a directory: give the --out directory of a render or the job directory of a submit")
    found = [p for p in base.rglob(f"*{STATS_SUFFIX}")
             if p.is_file() and not any(part.startswith(TMP_PREFIX) for part in p.relative_to(base).parts)]
    return sorted(found)


def collect_records(root: str | os.PathLike[str]) -> list[tuple[Path, dict[str, Any]]]:
    """Load and validate every Stats.1 record under ``root``.

    Raises NotFoundError when there is none and CloudError (with the schema's
    message and the file's name) when one is malformed.
    """
    files = find_stats_files(root)
    if not files:
        raise NotFoundError(
            f"no Stats.1 records (*{STATS_SUFFIX}) under {root}: run `pointsss render SHOT.usd --frames A-B --out {root}` first")
    # A render keeps a copy of each bake's record beside the cloud and under stats/:
    # the same record twice is one task, counted once.
    records: list[tuple[Path, dict[str, Any]]] = []
    seen: set[str] = set()
    for path in files:
        rec = load_stats(path)
        key = json.dumps(rec, sort_keys=True)
        if key not in seen:
            seen.add(key)
            records.append((path, rec))
    return records


def _phase_wall(rec: dict[str, Any], names: Iterable[str] | None = None) -> float:
    phases = rec.get("phases", {})
    keys = phases.keys() if names is None else [n for n in names if n in phases]
    return float(sum(phases[k]["wall_s"] for k in keys))


def _latest(records: list[tuple[Path, dict[str, Any]]]) -> tuple[Path, dict[str, Any]]:
    return max(records, key=lambda pr: (pr[1].get("created", ""), str(pr[0])))


def _frame_label(frame: float) -> str:
    return str(int(frame)) if float(frame).is_integer() else f"{frame:g}"


def _resolve_output(path: str, record_path: Path, root: Path) -> Path | None:
    p = Path(path)
    candidates = [p] if p.is_absolute() else [record_path.parent / p, root / p, Path.cwd() / p]
    for c in candidates:
        if c.is_file():
            return c
    return None


def _find_frame_image(shot: str, frame: float, recs: list[tuple[Path, dict[str, Any]]], root: Path) -> Path | None:
    # Prefer what the frame or assembly says it wrote, then the naming convention.
    for kind in ("frame", "assemble"):
        for path, rec in sorted(recs, key=lambda pr: pr[1].get("created", ""), reverse=True):
            if rec["kind"] != kind:
                continue
            for out in rec.get("outputs", []):
                if out.lower().endswith(".exr"):
                    found = _resolve_output(out, path, root)
                    if found is not None:
                        return found
    if float(frame).is_integer():
        for cand in (root / f"{shot}.{int(frame):04d}.exr", *root.rglob(f"{shot}.{int(frame):04d}.exr")):
            if cand.is_file():
                return cand
    return None


def frame_rows(records: list[tuple[Path, dict[str, Any]]], root: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """One row per (shot, frame), in that order; see the module docstring for the rules."""
    base = Path(root)
    groups: dict[tuple[str, float], list[tuple[Path, dict[str, Any]]]] = {}
    for path, rec in records:
        shot = rec.get("shot") or Path(rec["stage"]).stem
        groups.setdefault((shot, float(rec["frame"])), []).append((path, rec))

    rows = []
    for (shot, frame), recs in sorted(groups.items()):
        by_kind: dict[str, list[tuple[Path, dict[str, Any]]]] = {}
        for pr in recs:
            by_kind.setdefault(pr[1]["kind"], []).append(pr)
        bake = _latest(by_kind["bake"])[1] if "bake" in by_kind else None
        # A re-run tile overwrites its record; two records of one tile index keep the newest.
        tiles: dict[Any, tuple[Path, dict[str, Any]]] = {}
        for pr in by_kind.get("tile", []):
            t = pr[1].get("tile") or {}
            key = (t.get("index"), tuple(t.get("tiles", ())), str(pr[0]) if not t else None)
            if key not in tiles or pr[1].get("created", "") >= tiles[key][1].get("created", ""):
                tiles[key] = pr
        tile_recs = [r for _, r in tiles.values()]
        assembles = [_latest(by_kind["assemble"])[1]] if "assemble" in by_kind else []
        frame_rec = _latest(by_kind["frame"])[1] if "frame" in by_kind else None

        if bake is not None:
            samples = int(bake["counts"].get("samples", 0))
            memory = int(bake["memory"].get("cloud_bytes", 0))
            disk = int(bake["disk"].get("bytes_on_disk", 0))
            sampling_s = _phase_wall(bake)
        elif frame_rec is not None:  # only the frame's own summary is left
            samples = int(frame_rec["counts"].get("samples", 0))
            memory = int(frame_rec["memory"].get("cloud_bytes", 0))
            disk = int(frame_rec["disk"].get("bytes_on_disk", 0))
            sampling_s = _phase_wall(frame_rec, BAKE_PHASES)
        else:
            samples = memory = disk = 0
            sampling_s = 0.0

        if tile_recs or assembles:
            rendering_s = sum(_phase_wall(r) for r in tile_recs) + sum(_phase_wall(r) for r in assembles)
            shading = sum(int(r["counts"].get("shading_points", 0)) for r in tile_recs)
            nodes = sum(int(r["counts"].get("nodes_visited", 0)) for r in tile_recs)
        elif frame_rec is not None:
            rendering_s = _phase_wall(frame_rec) - _phase_wall(frame_rec, BAKE_PHASES)
            shading = int(frame_rec["counts"].get("shading_points", 0))
            nodes = int(frame_rec["counts"].get("nodes_visited", 0))
        else:
            rendering_s, shading, nodes = 0.0, 0, 0

        peak = max(int(r["memory"].get("peak_rss_bytes", 0)) for _, r in recs)
        digest = _digest(sorted(recs, key=lambda pr: str(pr[0])), base)
        image = _find_frame_image(shot, frame, recs, base)
        stages = sorted({r["stage"] for _, r in recs})
        rows.append({
            "shot": shot,
            "frame": frame,
            "stage": stages[0] if len(stages) == 1 else stages,
            "samples": samples,
            "memory_bytes": memory,
            "disk_bytes": disk,
            "sampling_s": sampling_s,
            "rendering_s": rendering_s,
            "total_s": sampling_s + rendering_s,
            "peak_rss_bytes": peak,
            "shading_points": shading,
            "nodes_visited": nodes,
            "nodes_per_point": (nodes / shading) if shading else 0.0,
            "tiles": len(tile_recs),
            "records": len(recs),
            "digest": digest,
            "image": str(image.relative_to(base)) if image is not None and image.is_relative_to(base) else (str(image) if image else None),
            "settings": _merged_settings(bake, tile_recs),
            "phases": _phase_sums([r for r in (bake, *tile_recs, *assembles) if r is not None]
                                  or ([frame_rec] if frame_rec else [])),
            "bytes_read": sum(int(r["disk"].get("bytes_read", 0)) for r in tile_recs),
            "chunks_read": sum(int(r["disk"].get("chunks_read", 0)) for r in tile_recs),
        })
    return rows


def _phase_sums(recs: Sequence[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Wall and CPU seconds per phase, summed over a frame's tasks."""
    out: dict[str, dict[str, float]] = {}
    for rec in recs:
        for name, ph in rec.get("phases", {}).items():
            e = out.setdefault(name, {"wall_s": 0.0, "cpu_s": 0.0})
            e["wall_s"] += float(ph["wall_s"])
            e["cpu_s"] += float(ph["cpu_s"])
    return out


#: The order phases are shown in (DESIGN's phase names); others follow alphabetically.
PHASE_ORDER = ("sampling", "lighting", "store_write", "store_read", "camera_rays", "irradiance", "knn", "traversal",
               "exr_write", "assemble")


def phase_cells(report: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Where the time went: wall and CPU seconds per phase over all frames (each frame's are in the JSON)."""
    tot: dict[str, dict[str, float]] = {}
    for r in report["rows"]:
        for n, ph in r.get("phases", {}).items():
            e = tot.setdefault(n, {"wall_s": 0.0, "cpu_s": 0.0})
            e["wall_s"] += ph["wall_s"]
            e["cpu_s"] += ph["cpu_s"]
    order = [n for n in PHASE_ORDER if n in tot] + sorted(set(tot) - set(PHASE_ORDER))
    all_wall = sum(e["wall_s"] for e in tot.values())
    header = ["Phase", "Wall", "CPU", "Share of wall"]
    body = [[n.replace("_", " "), f"{fmt_number(tot[n]['wall_s'])} s", f"{fmt_number(tot[n]['cpu_s'])} s",
             f"{100 * tot[n]['wall_s'] / all_wall:.1f} %" if all_wall else "-"] for n in order]
    read = sum(int(r.get("bytes_read", 0)) for r in report["rows"])
    chunks = sum(int(r.get("chunks_read", 0)) for r in report["rows"])
    if read or chunks:
        body.append(["cloud read by tiles", f"{fmt_number(read / MEGA)} MB", f"{chunks} chunks", ""])
    return header, body


def _merged_settings(bake: dict[str, Any] | None, tiles: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if bake is not None:
        out["bake"] = bake.get("settings", {})
    if tiles:
        out["evaluate"] = tiles[0].get("settings", {})
    return out


def totals(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    tot: dict[str, Any] = {"frames": len(rows)}
    for key in ("samples", "memory_bytes", "disk_bytes", "sampling_s", "rendering_s", "total_s",
                "peak_rss_bytes", "shading_points", "nodes_visited", "tiles"):
        vals = [r[key] for r in rows]
        tot[key] = _TOTAL_RULE.get(key, sum)(vals) if vals else 0
    tot["nodes_per_point"] = tot["nodes_visited"] / tot["shading_points"] if tot["shading_points"] else 0.0
    return tot


def _digest(records: list[tuple[Path, dict[str, Any]]], root: Path) -> str:
    h = hashlib.sha256()
    for path, rec in records:
        h.update(str(path.relative_to(root)).encode())
        h.update(json.dumps(rec, sort_keys=True).encode())
    return h.hexdigest()


# --------------------------------------------------------------------------- changes since the last run

CHANGE_KEYS = ("samples", "memory_bytes", "disk_bytes", "sampling_s", "rendering_s", "total_s", "peak_rss_bytes")


def load_previous(root: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The report.json an earlier run left in ``root``, or None (a damaged one is ignored with a note)."""
    path = Path(root) / REPORT_JSON
    if not path.is_file():
        return None
    try:
        prev = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as err:
        print(f"pointsss report: note: ignoring unreadable {path}: {err}", file=sys.stderr)
        return None
    if not isinstance(prev, dict) or prev.get("schema") != REPORT_SCHEMA or not isinstance(prev.get("rows"), list):
        print(f"pointsss report: note: ignoring {path}: not a {REPORT_SCHEMA} report", file=sys.stderr)
        return None
    return prev


def frame_key(row: dict[str, Any]) -> str:
    return f"{row['shot']}|{float(row['frame'])!r}"


def baselines(rows: Sequence[dict[str, Any]], previous: dict[str, Any] | None) -> dict[str, dict[str, Any]]:
    """Per frame, what it looked like in the last report that showed it different (its records changed since).

    A frame whose records are the ones the previous report saw keeps that
    report's baseline, so reporting twice, or a farm job adding frames one by
    one, does not erase the comparison with the run before. A frame the
    previous report did not have gets none.
    """
    if not previous:
        return {}
    prev_rows = {frame_key(r): r for r in previous.get("rows", []) if isinstance(r, dict) and "shot" in r and "frame" in r}
    prev_base = previous.get("baselines") or {}
    out: dict[str, dict[str, Any]] = {}
    for row in rows:
        k = frame_key(row)
        p = prev_rows.get(k)
        if p is None:
            continue
        if p.get("digest") == row["digest"]:
            if isinstance(prev_base.get(k), dict):
                out[k] = prev_base[k]
        else:
            out[k] = {"created": previous.get("created"),
                      "row": {key: p.get(key) for key in ("shot", "frame", "digest", *CHANGE_KEYS)}}
    return out


def compare(rows: Sequence[dict[str, Any]], base: dict[str, dict[str, Any]],
            previous: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """Per-frame deltas of the CHANGE_KEYS against each frame's baseline; frames gone since ``previous`` are flagged."""
    out = []
    for row in rows:
        b = base.get(frame_key(row))
        if b is None:
            continue
        prev = b["row"]
        entry: dict[str, Any] = {"shot": row["shot"], "frame": row["frame"], "since": b.get("created"),
                                 "status": "changed", "metrics": {}}
        for k in CHANGE_KEYS:
            x, y = float(prev.get(k, 0) or 0), float(row.get(k, 0) or 0)
            entry["metrics"][k] = {"previous": x, "current": y, "delta": y - x,
                                   "relative": ((y - x) / x) if x else (0.0 if y == x else None)}
        if all(m["delta"] == 0 for m in entry["metrics"].values()):
            entry["status"] = "unchanged"
        out.append(entry)
    current = {frame_key(r) for r in rows}
    for p in (previous or {}).get("rows", []):
        if isinstance(p, dict) and "shot" in p and "frame" in p and frame_key(p) not in current:
            out.append({"shot": p["shot"], "frame": p["frame"], "since": previous.get("created"), "status": "removed"})
    return sorted(out, key=lambda e: (e["shot"], float(e["frame"])))


# --------------------------------------------------------------------------- closed-form checks


def closed_form_checks(rows: Sequence[dict[str, Any]], root: Path) -> list[dict[str, Any]]:
    """Measured against closed form, for stages that carry one (the analytic examples).

    A stage opts in with root-layer custom data ``pointsss:closed_form``:
    ``{"radiance": [r, g, b], "window": [x0, y0, x1, y1], "description": "..."}``,
    the expected mean RGB radiance over a pixel window (end exclusive).
    """
    checks = []
    for row in rows:
        stage = row.get("stage")
        if not isinstance(stage, str) or not row.get("image"):
            continue
        expected = _stage_closed_form(stage, root)
        if expected is None:
            continue
        image_path = Path(row["image"]) if Path(row["image"]).is_absolute() else root / row["image"]
        try:
            pixels, _ = read_exr_channels(image_path, ("R", "G", "B"))
        except CloudError as err:
            checks.append({"shot": row["shot"], "frame": row["frame"], "error": str(err)})
            continue
        x0, y0, x1, y1 = (int(v) for v in expected["window"])
        window = pixels[y0:y1, x0:x1, :].reshape(-1, 3)
        measured = [float(v) for v in window.mean(axis=0)]
        want = [float(v) for v in expected["radiance"]]
        rel = [abs(m - w) / abs(w) if w else abs(m) for m, w in zip(measured, want)]
        checks.append({"shot": row["shot"], "frame": row["frame"], "description": expected.get("description", ""),
                       "window": [x0, y0, x1, y1], "closed_form": want, "measured": measured,
                       "relative_error": rel, "max_relative_error": max(rel)})
    return checks


def _stage_closed_form(stage: str, root: Path) -> dict[str, Any] | None:
    try:
        from pxr import Sdf
    except ImportError:  # pragma: no cover - usd-core is a dependency
        return None
    for cand in (Path(stage), root / stage, Path.cwd() / stage):
        if cand.is_file():
            layer = Sdf.Layer.FindOrOpen(str(cand))
            break
    else:
        return None
    if layer is None:
        return None
    data = dict(layer.customLayerData).get("pointsss:closed_form")
    if not data:
        return None
    data = {k: (list(v) if hasattr(v, "__len__") and not isinstance(v, str) else v) for k, v in dict(data).items()}
    if "radiance" not in data or "window" not in data or len(data["radiance"]) != 3 or len(data["window"]) != 4:
        return None
    return data


# --------------------------------------------------------------------------- build


def build_report(root: str | os.PathLike[str], *, previous: dict[str, Any] | None = None,
                 use_previous_file: bool = True) -> dict[str, Any]:
    """The report dict of every Stats.1 record under ``root``.

    ``previous`` (a Report.1 dict) is what "changed since the last run" compares
    against; by default it is ``root``/report.json when present (see
    ``baselines`` for how each frame's baseline is kept).
    """
    base = Path(root)
    records = collect_records(base)
    rows = frame_rows(records, base)
    digest = _digest(records, base)
    if previous is None and use_previous_file:
        previous = load_previous(base)
    base_rows = baselines(rows, previous)
    shots = sorted({r["shot"] for r in rows})
    report: dict[str, Any] = {
        "schema": REPORT_SCHEMA,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "directory": str(base),
        "shots": shots,
        "units": {c.key: c.unit for c in COLUMNS} | {"memory_bytes": "bytes", "disk_bytes": "bytes", "peak_rss_bytes": "bytes",
                                                     "samples": "points", "shading_points": "points"},
        "columns": [{"key": c.key, "title": c.title} for c in COLUMNS],
        "rows": rows,
        "totals": totals(rows),
        "records": len(records),
        "digest": digest,
        "versions": _versions(records),
        "checks": closed_form_checks(rows, base),
        "baselines": base_rows,
        "changes": compare(rows, base_rows, previous),
    }
    return report


def _versions(records: list[tuple[Path, dict[str, Any]]]) -> dict[str, str]:
    out: dict[str, str] = {}
    for _, rec in records:
        for k, v in rec.get("versions", {}).items():
            out.setdefault(k, v)
    return out


def save_report_json(report: dict[str, Any], root: str | os.PathLike[str]) -> Path:
    """Write ``root``/report.json (atomically): the baseline of the next run's comparison."""
    path = Path(root) / REPORT_JSON
    write_bytes_atomic(path, (json.dumps(report, indent=2, sort_keys=True) + "\n").encode(), ours=REPORT)
    return path


# --------------------------------------------------------------------------- text formats


def fmt_number(v: float | None) -> str:
    """A number for people: 4 significant figures at most, never an exponent above 1e-4."""
    if v is None:
        return "-"
    if not math.isfinite(v):
        return str(v)
    a = abs(v)
    if a == 0:
        return "0"
    if a >= 1000:
        return f"{v:.0f}"
    if a >= 100:
        return f"{v:.1f}"
    if a >= 10:
        return f"{v:.2f}"
    if a >= 1:
        return f"{v:.3f}"
    return f"{v:#.3g}"


def _cell(col: Column, row: dict[str, Any], *, total: bool = False) -> str:
    text = f"{fmt_number(col.value(row))} {col.unit}"
    if total and col.key in _TOTAL_RULE:
        text += " (max)"
    return text


def table_cells(report: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Header and body cells of the per-shot table (units on every number), totals last."""
    many_shots = len(report["shots"]) > 1
    header = (["Shot"] if many_shots else []) + ["Frame"] + [c.header for c in COLUMNS]
    body = []
    for row in report["rows"]:
        body.append(([row["shot"]] if many_shots else []) + [_frame_label(row["frame"])] + [_cell(c, row) for c in COLUMNS])
    body.append(([""] if many_shots else []) + [f"Total ({report['totals']['frames']} frame{'' if report['totals']['frames'] == 1 else 's'})"]
                + [_cell(c, report["totals"], total=True) for c in COLUMNS])
    return header, body


def _plain_table(header: list[str], body: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in body)) for i, h in enumerate(header)]
    def line(cells: list[str]) -> str:
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths))).rstrip()
    rule = "  ".join("-" * w for w in widths)
    out = [line(header), rule, *(line(r) for r in body[:-1]), rule, line(body[-1])]
    return "\n".join(out)


def _title(report: dict[str, Any]) -> str:
    shots = ", ".join(report["shots"])
    return f"pointsss report: {shots} — {len(report['rows'])} frame(s), {report['records']} stats record(s)"


def _checks_lines(report: dict[str, Any]) -> list[str]:
    lines = []
    for c in report["checks"]:
        label = f"{c['shot']} frame {_frame_label(c['frame'])}"
        if "error" in c:
            lines.append(f"closed form check, {label}: could not read the frame ({c['error']})")
            continue
        want = " ".join(f"{v:.5g}" for v in c["closed_form"])
        got = " ".join(f"{v:.5g}" for v in c["measured"])
        lines.append(f"closed form check, {label}: closed form RGB {want}, measured {got}, "
                     f"max relative error {100 * c['max_relative_error']:.2f} %"
                     + (f" ({c['description']})" if c.get("description") else ""))
    return lines


def _delta_text(key: str, m: dict[str, Any]) -> str:
    col = COLUMN_BY_KEY[key]
    d = m["delta"] * col.scale
    sign = "+" if d > 0 else ""
    rel = m.get("relative")
    pct = f" ({sign}{100 * rel:.1f} %)" if rel is not None and m["delta"] != 0 else ""
    return f"{sign}{fmt_number(d)} {col.unit}{pct}"


def change_cells(report: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    header = ["Shot", "Frame", "Status", "Since"] + [COLUMN_BY_KEY[k].header + " Δ" for k in CHANGE_KEYS]
    body = []
    for ch in report["changes"]:
        cells = [ch["shot"], _frame_label(ch["frame"]), ch["status"], str(ch.get("since") or "-")]
        if "metrics" in ch:
            cells += [_delta_text(k, ch["metrics"][k]) for k in CHANGE_KEYS]
        else:
            cells += ["-"] * len(CHANGE_KEYS)
        body.append(cells)
    return header, body


def _changes_intro(report: dict[str, Any]) -> str:
    return "What changed since the last run (each frame against the last report that showed it before it changed):"


def render_table(report: dict[str, Any], *, rich_terminal: bool | None = None, file: Any = None) -> str:
    """The per-shot table as text. On a terminal it is printed with rich and the plain text is returned."""
    header, body = table_cells(report)
    plain = [_title(report), "", _plain_table(header, body)]
    ph_header, ph_body = phase_cells(report)
    if ph_body:
        plain += ["", "Where the time went (all frames, every task):",
                  _plain_table(ph_header, ph_body + [[""] * len(ph_header)]).rstrip()]
    if report["checks"]:
        plain += ["", *_checks_lines(report)]
    if report["changes"]:
        ch_header, ch_body = change_cells(report)
        plain += ["", _changes_intro(report), _plain_table(ch_header, ch_body + [[""] * len(ch_header)]).rstrip()]
    text = "\n".join(plain) + "\n"
    out = file if file is not None else sys.stdout
    if rich_terminal is None:
        rich_terminal = bool(getattr(out, "isatty", lambda: False)())
    if rich_terminal:
        from rich.console import Console
        from rich.table import Table

        console = Console(file=out)
        needed = len(_plain_table(header, body).splitlines()[0]) + 3 * len(header) + 1
        if console.width < needed:  # wrapped numbers lose their units; let a narrow terminal scroll instead
            console = Console(file=out, width=needed)
        table = Table(title=_title(report), show_footer=False)
        for i, h in enumerate(header):
            table.add_column(h, justify="left" if i == 0 else "right")
        for r in body[:-1]:
            table.add_row(*r)
        table.add_row(*body[-1], style="bold", end_section=True)
        console.print(table)
        ph_header, ph_body = phase_cells(report)
        if ph_body:
            ph_table = Table(title="Where the time went (all frames, every task)")
            for i, h in enumerate(ph_header):
                ph_table.add_column(h, justify="left" if i == 0 else "right")
            for r in ph_body:
                ph_table.add_row(*r)
            console.print(ph_table)
        for line in _checks_lines(report):
            console.print(line, markup=False, highlight=False)
        if report["changes"]:
            ch_header, ch_body = change_cells(report)
            ch_table = Table(title=_changes_intro(report))
            for h in ch_header:
                ch_table.add_column(h, justify="right")
            for r in ch_body:
                ch_table.add_row(*r)
            console.print(ch_table)
    return text


def render_csv(report: dict[str, Any]) -> str:
    """One line per frame plus a totals line; the unit of each column is in its header."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["shot", "frame"] + [c.title for c in COLUMNS])
    for row in report["rows"]:
        writer.writerow([row["shot"], _frame_label(row["frame"])] + [f"{c.value(row):.6g}" for c in COLUMNS])
    writer.writerow(["TOTAL", ""] + [f"{c.value(report['totals']):.6g}" for c in COLUMNS])
    return buf.getvalue()


def render_md(report: dict[str, Any]) -> str:
    header, body = table_cells(report)
    def line(cells: list[str]) -> str:
        return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"
    body = body[:-1] + [[f"**{c}**" if c else c for c in body[-1]]]
    out = [f"# {_title(report)}", "", line(header), "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|",
           *(line(r) for r in body)]
    ph_header, ph_body = phase_cells(report)
    if ph_body:
        out += ["", "Where the time went (all frames, every task):", "", line(ph_header),
                "|" + "|".join(["---"] + ["---:"] * (len(ph_header) - 1)) + "|", *(line(r) for r in ph_body)]
    if report["checks"]:
        out += ["", *(f"- {s}" for s in _checks_lines(report))]
    if report["changes"]:
        ch_header, ch_body = change_cells(report)
        out += ["", _changes_intro(report), "", line(ch_header), "|" + "|".join(["---"] * len(ch_header)) + "|",
                *(line(r) for r in ch_body)]
    return "\n".join(out) + "\n"


def render_json(report: dict[str, Any]) -> str:
    return json.dumps(report, indent=2, sort_keys=True) + "\n"


def parse_number(cell: str) -> float | None:
    """The number at the start of a table cell ("1.25 MB (max)" -> 1.25); None for "-"."""
    token = cell.strip().split(" ", 1)[0].replace("*", "")
    if token in ("", "-"):
        return None
    return float(token)


# --------------------------------------------------------------------------- images


def read_exr_channels(path: str | os.PathLike[str], names: Sequence[str]) -> tuple[Any, dict[str, int]]:
    """Channels ``names`` of an EXR as a float32 (H, W, len(names)) array over its display window.

    Raises CloudError naming the file when it cannot be read or lacks a channel.
    """
    import numpy as np
    import OpenImageIO as oiio

    p = str(path)
    buf = oiio.ImageBuf(p)
    if buf.has_error:
        raise CloudError(f"cannot read image {p}: {buf.geterror()}")
    spec = buf.spec()
    index = {n: i for i, n in enumerate(spec.channelnames)}
    missing = [n for n in names if n not in index]
    if missing:
        raise CloudError(f"image {p} has no channel {', '.join(missing)} (it has {', '.join(spec.channelnames)})")
    roi = oiio.ROI(spec.full_x, spec.full_x + spec.full_width, spec.full_y, spec.full_y + spec.full_height, 0, 1,
                   0, spec.nchannels)
    pixels = buf.get_pixels(oiio.FLOAT, roi)
    if pixels is None or buf.has_error:
        raise CloudError(f"cannot read the pixels of {p}: {buf.geterror()}")
    pixels = np.asarray(pixels, dtype=np.float32).reshape(spec.full_height, spec.full_width, spec.nchannels)
    return pixels[:, :, [index[n] for n in names]], index


def exr_channel_names(path: str | os.PathLike[str]) -> list[str]:
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(str(path))
    if buf.has_error:
        raise CloudError(f"cannot read image {path}: {buf.geterror()}")
    return list(buf.spec().channelnames)


def _downsample(arr: Any, max_width: int) -> Any:
    import numpy as np

    h, w = arr.shape[:2]
    f = max(1, math.ceil(w / max_width))
    if f == 1:
        return arr
    h2, w2 = h // f, w // f
    arr = arr[: h2 * f, : w2 * f]
    return arr.reshape(h2, f, w2, f, *arr.shape[2:]).mean(axis=(1, 3)).astype(np.float32)


def srgb_encode(linear: Any) -> Any:
    """Linear [0, 1] -> sRGB-encoded [0, 1] (IEC 61966-2-1 transfer function)."""
    import numpy as np

    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def tone_map(rgb: Any, exposure_scale: float) -> Any:
    """Scene-linear RGB -> 8-bit sRGB: scale, Reinhard on luminance-ish max, sRGB curve."""
    import numpy as np

    x = np.maximum(np.nan_to_num(rgb, nan=0.0, posinf=0.0, neginf=0.0), 0.0) * exposure_scale
    x = x / (1.0 + x)  # keeps highlights from clipping hard
    return (srgb_encode(x) * 255.0 + 0.5).astype(np.uint8)


def exposure_for(images: Sequence[Any]) -> float:
    """One scale for all frames of a shot (so flicker shows): the 99th percentile of the lit pixels maps to sRGB ~0.8."""
    import numpy as np

    vals = [img[img > 0] for img in images if img is not None and img.size]
    vals = [v for v in vals if v.size]
    if not vals:
        return 1.0
    p99 = float(np.percentile(np.concatenate(vals), 99))
    return 1.5 / p99 if p99 > 0 else 1.0  # x/(1+x) = 0.6 at x = 1.5: sRGB 0.8, highlights kept


def png_base64(rgb_or_gray: Any) -> str:
    """An image array (uint8 RGB, or float gray already in [0, 1]) as a base64 PNG."""
    from matplotlib.image import imsave

    buf = io.BytesIO()
    imsave(buf, rgb_or_gray, format="png")
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _fig_base64(fig: Any) -> str:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def heat_map_base64(nodes: Any, title: str, label: str = "nodes visited per pixel") -> str:
    """Nodes visited per pixel (or any per-pixel figure) as a colour-mapped PNG with a colour bar."""
    import numpy as np
    from matplotlib.figure import Figure

    h, w = nodes.shape
    fig = Figure(figsize=(4.0, 4.0 * h / w + 0.6), layout="constrained")
    ax = fig.add_subplot()
    vmax = float(np.percentile(nodes, 99.5)) if nodes.size and np.any(nodes > 0) else 1.0
    im = ax.imshow(nodes, cmap="inferno", vmin=0.0, vmax=max(vmax, 1e-9), interpolation="nearest")
    ax.set_axis_off()
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, shrink=0.8, label=label)
    return _fig_base64(fig)


def cost_plot_base64(report: dict[str, Any]) -> str:
    """Per-frame cost: point sampling and rendering seconds, stacked; memory on a second axis."""
    import numpy as np
    from matplotlib.figure import Figure

    rows = report["rows"]
    labels = [(f"{r['shot']} " if len(report["shots"]) > 1 else "") + _frame_label(r["frame"]) for r in rows]
    x = np.arange(len(rows))
    sampling = np.array([r["sampling_s"] for r in rows])
    rendering = np.array([r["rendering_s"] for r in rows])
    fig = Figure(figsize=(max(5.0, 0.5 * len(rows) + 3), 3.2), layout="constrained")
    ax = fig.add_subplot()
    ax.bar(x, sampling, label="point sampling (s)", color="#4c78a8")
    ax.bar(x, rendering, bottom=sampling, label="rendering (s)", color="#f58518")
    ax.set_xticks(x, labels, rotation=45 if len(rows) > 12 else 0)
    ax.set_xlabel("frame")
    ax.set_ylabel("wall time (s)")
    ax.set_title("Cost per frame")
    ax2 = ax.twinx()
    ax2.plot(x, [r["memory_bytes"] / MEGA for r in rows], "o-", color="#54a24b", label="cloud memory (MB)")
    ax2.set_ylabel("cloud memory (MB)")
    ax2.set_ylim(bottom=0)
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=3, fontsize=8, frameon=False)
    return _fig_base64(fig)


def frame_images(report: dict[str, Any], root: Path, *, max_width: int = 320) -> list[dict[str, Any]]:
    """Thumbnail and nodes heat map (base64 PNGs) per frame, or a note saying why there is none."""
    import numpy as np

    loaded = []
    for row in report["rows"]:
        entry: dict[str, Any] = {"shot": row["shot"], "frame": row["frame"], "thumbnail": None, "heat_map": None, "notes": []}
        rgb = nodes = None
        if not row.get("image"):
            entry["notes"].append("no frame EXR found")
        else:
            path = Path(row["image"]) if Path(row["image"]).is_absolute() else root / row["image"]
            try:
                names = exr_channel_names(path)
                rgb = _downsample(read_exr_channels(path, ("R", "G", "B"))[0], max_width)
                node_channels = [n for n in names if n.startswith("sss_nodes.")]
                if node_channels:
                    nodes = _downsample(read_exr_channels(path, node_channels[:1])[0][:, :, 0], max_width)
                else:
                    entry["notes"].append("no sss_nodes layer in the EXR: no heat map")
            except CloudError as err:
                entry["notes"].append(str(err))
        loaded.append((entry, rgb, nodes))
    scale = exposure_for([rgb for _, rgb, _ in loaded])
    for entry, rgb, nodes in loaded:
        if rgb is not None:
            entry["thumbnail"] = png_base64(tone_map(rgb, scale))
        if nodes is not None:
            entry["heat_map"] = heat_map_base64(np.asarray(nodes, dtype=np.float64),
                                                f"frame {_frame_label(entry['frame'])}: nodes visited")
    return [e for e, _, _ in loaded]


# --------------------------------------------------------------------------- html

_CSS = """
body { font-family: system-ui, sans-serif; margin: 24px; color: #222; background: #fff; }
h1 { font-size: 20px; } h2 { font-size: 16px; margin-top: 28px; }
table { border-collapse: collapse; font-size: 13px; }
th, td { border: 1px solid #bbb; padding: 4px 8px; text-align: right; white-space: nowrap; }
th { background: #e8eef6; } td:first-child, th:first-child { text-align: left; }
tr.total td { font-weight: bold; background: #f4f4f4; }
.frames { display: flex; flex-wrap: wrap; gap: 16px; }
.frame { border: 1px solid #ccc; padding: 8px; }
.frame img { display: block; margin: 4px 0; image-rendering: pixelated; }
.note { color: #a33; font-size: 12px; } .meta { color: #555; font-size: 12px; }
.ok { color: #161; } .bad { color: #a11; }
"""


def _html_table(header: list[str], body: list[list[str]], *, total_last: bool = False, cls: str = "") -> str:
    out = [f'<table class="{cls}">' if cls else "<table>", "<thead><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr></thead><tbody>"]
    for i, r in enumerate(body):
        is_total = total_last and i == len(body) - 1
        out.append(("<tr class=\"total\">" if is_total else "<tr>") + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>")
    out.append("</tbody></table>")
    return "\n".join(out)


def render_html(report: dict[str, Any], root: str | os.PathLike[str], *, extra_sections: Sequence[str] = ()) -> str:
    """One self-contained HTML page: table, thumbnails, heat maps, cost plot (images embedded as base64 PNG)."""
    base = Path(root)
    header, body = table_cells(report)
    parts = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{html.escape(_title(report))}</title>", f"<style>{_CSS}</style></head><body>",
        f"<h1>{html.escape(_title(report))}</h1>",
        f'<p class="meta">Directory {html.escape(report["directory"])} · generated {html.escape(report["created"])} · '
        + html.escape(", ".join(f"{k} {v}" for k, v in sorted(report["versions"].items()))) + "</p>",
        "<h2>Per-shot table</h2>",
        '<p class="meta">Samples in M points (10<sup>6</sup>), sizes in MB (10<sup>6</sup> bytes), times in wall seconds. '
        "Memory: the cloud structures in memory. Rendering: all tiles and the assembly, summed. Totals: sums, except memory (max).</p>",
        _html_table(header, body, total_last=True, cls="report"),
    ]
    if report["checks"]:
        parts.append("<h2>Closed-form checks</h2><ul>")
        for line, c in zip(_checks_lines(report), report["checks"]):
            ok = "error" not in c and c["max_relative_error"] <= 0.02
            parts.append(f'<li class="{"ok" if ok else "bad"}">{html.escape(line)}</li>')
        parts.append("</ul>")
    if report["changes"]:
        ch_header, ch_body = change_cells(report)
        parts += [f"<h2>{html.escape(_changes_intro(report))}</h2>", _html_table(ch_header, ch_body, cls="changes")]
    ph_header, ph_body = phase_cells(report)
    if ph_body:
        parts += ["<h2>Where the time went</h2>",
                  '<p class="meta">Wall and CPU seconds per phase, summed over every frame\'s bake, tiles and '
                  "assembly (CPU above wall: the phase ran threads); and what the tiles read of the clouds.</p>",
                  _html_table(ph_header, ph_body, cls="phases")]
    parts.append("<h2>Frames</h2>")
    parts.append('<p class="meta">Thumbnails: SSS radiance, one exposure for the whole shot, tone-mapped to sRGB. '
                 "Heat maps: tree nodes visited per pixel (the cost of each pixel).</p>")
    parts.append('<div class="frames">')
    for entry in frame_images(report, base):
        label = (f"{entry['shot']} " if len(report["shots"]) > 1 else "") + f"frame {_frame_label(entry['frame'])}"
        parts.append(f'<div class="frame"><div><b>{html.escape(label)}</b></div>')
        if entry["thumbnail"]:
            parts.append(f'<img class="thumbnail" alt="{html.escape(label)} thumbnail" width="320" src="data:image/png;base64,{entry["thumbnail"]}">')
        if entry["heat_map"]:
            parts.append(f'<img class="heatmap" alt="{html.escape(label)} nodes visited" width="320" src="data:image/png;base64,{entry["heat_map"]}">')
        for note in entry["notes"]:
            parts.append(f'<div class="note">{html.escape(note)}</div>')
        parts.append("</div>")
    parts.append("</div>")
    parts += ["<h2>Cost per frame</h2>",
              f'<img class="plot" alt="cost per frame" src="data:image/png;base64,{cost_plot_base64(report)}">']
    parts += list(extra_sections)
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


# --------------------------------------------------------------------------- entry point


def report_dir(root: str | os.PathLike[str]) -> Path:
    """``root``, or the output folder a job folder names (a submit's --job-dir apart from its --out)."""
    from ..farm.job import recorded_output_dir

    base = Path(root)
    target = recorded_output_dir(base) if base.is_dir() else None
    if target is not None and target.resolve() != base.resolve():
        if not target.is_dir():
            raise NotFoundError(f"job folder {base} writes to {target}, which does not exist (yet): run the job, or "
                                "check that this machine sees the output folder at that path")
        print(f"pointsss report: job folder {base} writes to {target}: reporting that", file=sys.stderr)
        return target
    return base


def write_report(root: str | os.PathLike[str], fmt: str = "table", output: str | os.PathLike[str] | None = None, *,
                 save: bool = True, stdout: Any = None) -> dict[str, Any]:
    """Build the report of ``root`` and emit it in ``fmt`` (see the CLI). Returns the report dict.

    Text formats go to ``stdout`` unless ``output`` is given; html goes to
    ``root``/report.html by default. With ``save``, ``root``/report.json is
    updated so that the next run can show what changed.
    """
    if fmt not in FORMATS:
        raise InputError(f"unknown report format {fmt!r}: expected one of {', '.join(FORMATS)}")
    base = report_dir(root)
    report = build_report(base)
    out = stdout if stdout is not None else sys.stdout
    if fmt == "html":
        from .study import find_study_records, study_html_section

        sections = [study_html_section(rec, path.parent) for path, rec in find_study_records(base)]
        text = render_html(report, base, extra_sections=sections)
        target = Path(output) if output else base / REPORT_HTML
        write_bytes_atomic(target, text.encode("utf-8"), ours=REPORT)
        print(f"wrote {target}", file=out)
    else:
        renderers: dict[str, Callable[[dict[str, Any]], str]] = {"json": render_json, "csv": render_csv, "md": render_md}
        if fmt == "table":
            if output:
                text = render_table(report, rich_terminal=False, file=io.StringIO())
            else:
                text = render_table(report, file=out)
                if not getattr(out, "isatty", lambda: False)():
                    out.write(text)
        else:
            text = renderers[fmt](report)
        if output:
            write_bytes_atomic(output, text.encode("utf-8"), ours=REPORT)
        elif fmt != "table":
            out.write(text)
    if save:
        try:
            save_report_json(report, base)
        except OSError as err:  # a read-only shot directory still gets its report
            print(f"pointsss report: note: could not save {base / REPORT_JSON}: {err}", file=sys.stderr)
    return report
