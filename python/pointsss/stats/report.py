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

import datetime as _dt
import hashlib
import io
import json
import os
import sys
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from ..atomic import TMP_PREFIX, write_bytes_atomic
from ..errors import CloudError, InputError, NotFoundError
from ..outputs import REPORT
from .images import read_exr_channels
from .report_format import (CHANGE_KEYS, COLUMNS, FORMATS, TOTAL_RULE, render_csv, render_html, render_json, render_md,
                            render_table)
from .record import load_stats

REPORT_SCHEMA = "Report.1"
REPORT_JSON = "report.json"
REPORT_HTML = "report.html"
STATS_SUFFIX = ".stats.json"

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
        tot[key] = TOTAL_RULE.get(key, sum)(vals) if vals else 0
    tot["nodes_per_point"] = tot["nodes_visited"] / tot["shading_points"] if tot["shading_points"] else 0.0
    return tot


def _digest(records: list[tuple[Path, dict[str, Any]]], root: Path) -> str:
    h = hashlib.sha256()
    for path, rec in records:
        h.update(str(path.relative_to(root)).encode())
        h.update(json.dumps(rec, sort_keys=True).encode())
    return h.hexdigest()


# --------------------------------------------------------------------------- changes since the last run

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
        from ..shot.study import find_study_records, study_html_section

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
