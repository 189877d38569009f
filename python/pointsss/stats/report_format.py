"""How a report (Report.1, ``pointsss.stats.report.build_report``) is shown: its
columns, with their headers, units and scales; the per-shot table as plain
text (rich on a terminal), CSV, Markdown, JSON and one self-contained HTML
page with thumbnails, heat maps and the cost plot. Every format shows the same
cells (``table_cells``, ``phase_cells``, ``change_cells``).
"""

from __future__ import annotations

import csv
import html
import io
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from ..errors import CloudError
from .formats import fmt_number, html_page, html_table, is_terminal, md_row, md_rule, plain_table, rich_table
from .images import (downsample, exposure_for, exr_channel_names, figure_base64, heat_map_base64, png_base64,
                     read_exr_channels, tone_map)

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

#: How each column adds up in the totals row: memory figures are peaks, not sums.
TOTAL_RULE = {"memory_bytes": max, "peak_rss_bytes": max}

#: What "changed since the last run" compares, per frame.
CHANGE_KEYS = ("samples", "memory_bytes", "disk_bytes", "sampling_s", "rendering_s", "total_s", "peak_rss_bytes")


def frame_label(frame: float) -> str:
    """A frame as shown in a table: 1001, or 1001.25 for a subframe."""
    return str(int(frame)) if float(frame).is_integer() else f"{frame:g}"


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



# --------------------------------------------------------------------------- text formats


def _cell(col: Column, row: dict[str, Any], *, total: bool = False) -> str:
    text = f"{fmt_number(col.value(row))} {col.unit}"
    if total and col.key in TOTAL_RULE:
        text += " (max)"
    return text


def table_cells(report: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Header and body cells of the per-shot table (units on every number), totals last."""
    many_shots = len(report["shots"]) > 1
    header = (["Shot"] if many_shots else []) + ["Frame"] + [c.header for c in COLUMNS]
    body = []
    for row in report["rows"]:
        body.append(([row["shot"]] if many_shots else []) + [frame_label(row["frame"])] + [_cell(c, row) for c in COLUMNS])
    body.append(([""] if many_shots else []) + [f"Total ({report['totals']['frames']} frame{'' if report['totals']['frames'] == 1 else 's'})"]
                + [_cell(c, report["totals"], total=True) for c in COLUMNS])
    return header, body


#: the heading of the per-phase table
PHASES_TITLE = "Where the time went (all frames, every task)"


def report_title(report: dict[str, Any]) -> str:
    shots = ", ".join(report["shots"])
    return f"pointsss report: {shots} — {len(report['rows'])} frame(s), {report['records']} stats record(s)"


def checks_lines(report: dict[str, Any]) -> list[str]:
    lines = []
    for c in report["checks"]:
        label = f"{c['shot']} frame {frame_label(c['frame'])}"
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
        cells = [ch["shot"], frame_label(ch["frame"]), ch["status"], str(ch.get("since") or "-")]
        if "metrics" in ch:
            cells += [_delta_text(k, ch["metrics"][k]) for k in CHANGE_KEYS]
        else:
            cells += ["-"] * len(CHANGE_KEYS)
        body.append(cells)
    return header, body


def changes_intro(report: dict[str, Any]) -> str:
    return "What changed since the last run (each frame against the last report that showed it before it changed):"


def render_table(report: dict[str, Any], *, rich_terminal: bool | None = None, file: Any = None) -> str:
    """The per-shot table as text. On a terminal it is printed with rich and the plain text is returned."""
    header, body = table_cells(report)
    plain = [report_title(report), "", plain_table(header, body)]
    ph_header, ph_body = phase_cells(report)
    if ph_body:
        plain += ["", f"{PHASES_TITLE}:", plain_table(ph_header, ph_body + [[""] * len(ph_header)]).rstrip()]
    if report["checks"]:
        plain += ["", *checks_lines(report)]
    if report["changes"]:
        ch_header, ch_body = change_cells(report)
        plain += ["", changes_intro(report), plain_table(ch_header, ch_body + [[""] * len(ch_header)]).rstrip()]
    text = "\n".join(plain) + "\n"
    out = file if file is not None else sys.stdout
    if rich_terminal if rich_terminal is not None else is_terminal(out):
        _print_rich(report, out, header, body)
    return text


def _print_rich(report: dict[str, Any], out: Any, header: list[str], body: list[list[str]]) -> None:
    from rich.console import Console

    console = Console(file=out)
    needed = len(plain_table(header, body).splitlines()[0]) + 3 * len(header) + 1
    if console.width < needed:  # wrapped numbers lose their units; let a narrow terminal scroll instead
        console = Console(file=out, width=needed)
    console.print(rich_table(report_title(report), header, body, styles=[None] * (len(body) - 1) + ["bold"],
                             end_section_last=True))
    ph_header, ph_body = phase_cells(report)
    if ph_body:
        console.print(rich_table(PHASES_TITLE, ph_header, ph_body))
    for line in checks_lines(report):
        console.print(line, markup=False, highlight=False)
    if report["changes"]:
        ch_header, ch_body = change_cells(report)
        console.print(rich_table(changes_intro(report), ch_header, ch_body, first_left=False))


def render_csv(report: dict[str, Any]) -> str:
    """One line per frame plus a totals line; the unit of each column is in its header."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["shot", "frame"] + [c.title for c in COLUMNS])
    for row in report["rows"]:
        writer.writerow([row["shot"], frame_label(row["frame"])] + [f"{c.value(row):.6g}" for c in COLUMNS])
    writer.writerow(["TOTAL", ""] + [f"{c.value(report['totals']):.6g}" for c in COLUMNS])
    return buf.getvalue()


def render_md(report: dict[str, Any]) -> str:
    header, body = table_cells(report)
    body = body[:-1] + [[f"**{c}**" if c else c for c in body[-1]]]
    out = [f"# {report_title(report)}", "", md_row(header), md_rule(len(header)), *(md_row(r) for r in body)]
    ph_header, ph_body = phase_cells(report)
    if ph_body:
        out += ["", f"{PHASES_TITLE}:", "", md_row(ph_header), md_rule(len(ph_header)), *(md_row(r) for r in ph_body)]
    if report["checks"]:
        out += ["", *(f"- {s}" for s in checks_lines(report))]
    if report["changes"]:
        ch_header, ch_body = change_cells(report)
        out += ["", changes_intro(report), "", md_row(ch_header), md_rule(len(ch_header), numbers=False),
                *(md_row(r) for r in ch_body)]
    return "\n".join(out) + "\n"


def render_json(report: dict[str, Any]) -> str:
    return json.dumps(report, indent=2, sort_keys=True) + "\n"


# --------------------------------------------------------------------------- images

def cost_plot_base64(report: dict[str, Any]) -> str:
    """Per-frame cost: point sampling and rendering seconds, stacked; memory on a second axis."""
    import numpy as np
    from matplotlib.figure import Figure

    rows = report["rows"]
    labels = [(f"{r['shot']} " if len(report["shots"]) > 1 else "") + frame_label(r["frame"]) for r in rows]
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
    return figure_base64(fig)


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
                rgb = downsample(read_exr_channels(path, ("R", "G", "B"))[0], max_width)
                node_channels = [n for n in names if n.startswith("sss_nodes.")]
                if node_channels:
                    nodes = downsample(read_exr_channels(path, node_channels[:1])[0][:, :, 0], max_width)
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
                                                f"frame {frame_label(entry['frame'])}: nodes visited")
    return [e for e, _, _ in loaded]


# --------------------------------------------------------------------------- html

def render_html(report: dict[str, Any], root: str | os.PathLike[str], *, extra_sections: Sequence[str] = ()) -> str:
    """One self-contained HTML page: table, thumbnails, heat maps, cost plot (images embedded as base64 PNG)."""
    base = Path(root)
    header, body = table_cells(report)
    parts = [
        f'<p class="meta">Directory {html.escape(report["directory"])} · generated {html.escape(report["created"])} · '
        + html.escape(", ".join(f"{k} {v}" for k, v in sorted(report["versions"].items()))) + "</p>",
        "<h2>Per-shot table</h2>",
        '<p class="meta">Samples in M points (10<sup>6</sup>), sizes in MB (10<sup>6</sup> bytes), times in wall seconds. '
        "Memory: the cloud structures in memory. Rendering: all tiles and the assembly, summed. Totals: sums, except memory (max).</p>",
        html_table(header, body, total_last=True, cls="report"),
    ]
    if report["checks"]:
        parts.append("<h2>Closed-form checks</h2><ul>")
        for line, c in zip(checks_lines(report), report["checks"]):
            ok = "error" not in c and c["max_relative_error"] <= 0.02
            parts.append(f'<li class="{"ok" if ok else "bad"}">{html.escape(line)}</li>')
        parts.append("</ul>")
    if report["changes"]:
        ch_header, ch_body = change_cells(report)
        parts += [f"<h2>{html.escape(changes_intro(report))}</h2>", html_table(ch_header, ch_body, cls="changes")]
    ph_header, ph_body = phase_cells(report)
    if ph_body:
        parts += ["<h2>Where the time went</h2>",
                  '<p class="meta">Wall and CPU seconds per phase, summed over every frame\'s bake, tiles and '
                  "assembly (CPU above wall: the phase ran threads); and what the tiles read of the clouds.</p>",
                  html_table(ph_header, ph_body, cls="phases")]
    parts.append("<h2>Frames</h2>")
    parts.append('<p class="meta">Thumbnails: SSS radiance, one exposure for the whole shot, tone-mapped to sRGB. '
                 "Heat maps: tree nodes visited per pixel (the cost of each pixel).</p>")
    parts.append('<div class="frames">')
    for entry in frame_images(report, base):
        label = (f"{entry['shot']} " if len(report["shots"]) > 1 else "") + f"frame {frame_label(entry['frame'])}"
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
    return html_page(report_title(report), parts)


