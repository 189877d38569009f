"""The speed-against-error study: what density and disk size does a shot need?

``run_study`` renders a reference frame from a cloud ``reference_density``
times denser than the base density (the bake's own default, or the spacing
asked for), with the plain method (disk off) and a tight tree. It then sweeps
cloud density (fractions of the reference's), disk off and on, ``disk_scale``
and ``max_solid_angle``, and for each setting measures:

- time: the bake and the evaluation of the whole frame (wall seconds);
- bytes of the cloud store on disk;
- error over the SSS pixels against the reference (see ERROR_DEFINITION);
- temporal flicker when several frames are given: every frame re-samples its
  cloud with a different seed, as on a farm, and the flicker is the mean
  absolute frame-to-frame difference over pixels whose reference does not
  change, relative to the mean reference radiance.

The sweep's clouds use other seeds than the reference's, so that even the
plain method at the reference density shows its sampling error.

Everything runs through the in-process pipeline: ``pointsss.bake.bake`` and
``pointsss.evaluate.evaluate_tile`` (one tile covering the frame). The study sits
with the render above the bake and the evaluation (``pointsss.shot``); its
tables and pages use the report's building blocks (``pointsss.stats.formats``,
``pointsss.stats.images``).

Output in the study directory: ``study.json`` (a Study.1 record,
schemas/study.schema.json), ``study.html`` (one self-contained page: verdict,
table, the speed-against-error plot with its Pareto front, thumbnails), the
frame EXRs under ``frames/``. The verdict answers the technique's question:
at about 1/10 the samples, is the disk-corrected image within the error of
the plain method at full density?
"""

from __future__ import annotations

import datetime as _dt
import html
import json
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from ..atomic import write_bytes_atomic
from ..errors import InputError, NotFoundError
from ..limits import SEED_SPAN
from ..outputs import STUDY
from ..schema import validate
from ..stats.formats import fmt_number, html_page, html_table, is_terminal, plain_table, rich_table
from ..stats.images import exposure_for, figure_base64, heat_map_base64, png_base64, read_exr_channels, tone_map

STUDY_JSON = "study.json"
STUDY_HTML = "study.html"

DEFAULT_REFERENCE_DENSITY = 12.0
DEFAULT_DENSITIES = (1.0, 0.5, 0.25, 0.125, 1.0 / 12.0)
#: Reference traversal (steradians): far tighter than the integrator's default, so that the reference's own
#: tree error stays well under the errors measured (docs/performance.md, "Speed against error").
DEFAULT_REFERENCE_MAX_SOLID_ANGLE = 0.005
#: The verdict compares the disk method at the density nearest this fraction of the reference's.
VERDICT_FRACTION = 0.1
#: Relative errors are taken against max(reference, this fraction of the mean reference radiance), per channel,
#: so that pixels that are nearly black in the reference do not dominate.
ERROR_FLOOR = 0.01
#: A reference pixel "does not change" between frames when it moves less than this, relatively.
STABLE_TOLERANCE = 1e-3

ERROR_DEFINITION = (
    "Per SSS pixel (reference alpha > 0 and reference radiance > 0) and channel: e = |L - L_ref| / "
    f"max(L_ref, {ERROR_FLOOR} x mean L_ref of the channel). rel_rmse = sqrt(mean e^2), p99 = 99th percentile of e, "
    "max = max e, all over the frame given by --frame. Flicker: mean |L_f+1 - L_f| over the pixels whose reference "
    f"changes by less than {STABLE_TOLERANCE:g} (relative) between consecutive frames, divided by the mean reference "
    "radiance there, averaged over the frame pairs.")

Progress = Callable[[str], None]


@dataclass(frozen=True)
class Setting:
    density: float
    disk: bool
    disk_scale: float | None
    max_solid_angle: float | None

    @property
    def label(self) -> str:
        parts = [f"d={_fraction(self.density)}", "disk" if self.disk else "plain"]
        if self.disk and self.disk_scale is not None:
            parts.append(f"s={self.disk_scale:g}")
        if self.max_solid_angle is not None:
            parts.append(f"eps={self.max_solid_angle:g}")
        return " ".join(parts)


def _fraction(d: float) -> str:
    if d >= 1 or not d > 0:
        return f"{d:g}"
    inv = 1.0 / d
    return f"1/{inv:.0f}" if abs(inv - round(inv)) < 1e-2 * inv else f"{d:.3g}"


def parse_float_list(text: str | Sequence[float] | None, what: str, *, positive: bool = True) -> list[float] | None:
    """``"1,0.5,1/4"`` -> [1.0, 0.5, 0.25]; None stays None; a clear error otherwise."""
    if text is None:
        return None
    if not isinstance(text, str):
        vals = [float(v) for v in text]
    else:
        vals = []
        for part in text.split(","):
            part = part.strip()
            if not part:
                continue
            try:
                if "/" in part:
                    num, den = part.split("/", 1)
                    vals.append(float(num) / float(den))
                else:
                    vals.append(float(part))
            except (ValueError, ZeroDivisionError):
                raise InputError(f"{what} {text!r}: {part!r} is not a number (use e.g. 1,0.5,0.25 or 1/12)") from None
    if not vals:
        raise InputError(f"{what} {text!r} lists no values")
    for v in vals:
        if not math.isfinite(v) or (positive and v <= 0):
            raise InputError(f"{what} {text!r}: every value must be a finite number above 0, not {v:g}")
    return vals


def sweep_settings(densities: Sequence[float], disk_scales: Sequence[float] | None,
                   max_solid_angles: Sequence[float] | None) -> list[Setting]:
    """Every density × (plain, disk at each scale) × each max solid angle; the plain method has no disk scale."""
    scales: list[float | None] = list(disk_scales) if disk_scales else [None]
    angles: list[float | None] = list(max_solid_angles) if max_solid_angles else [None]
    out: list[Setting] = []
    for d in sorted(set(densities), reverse=True):
        if d > 1.0 + 1e-12:
            raise InputError(f"density {d:g} is above 1: densities are fractions of the reference's (1 = as dense)")
        for eps in angles:
            out.append(Setting(d, False, None, eps))
            out.extend(Setting(d, True, s, eps) for s in scales)
    return out


# ------------------------------------------------------------------ error measures


def sss_mask(ref_rgba: np.ndarray) -> np.ndarray:
    """Pixels the reference shows an SSS surface in, lit: alpha > 0 and some radiance."""
    return (ref_rgba[..., 3] > 0) & (ref_rgba[..., :3].sum(axis=-1) > 0)


def relative_errors(image_rgb: np.ndarray, ref_rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Per pixel and channel relative error over ``mask`` (see ERROR_DEFINITION), flattened."""
    ref = ref_rgb[mask].astype(np.float64)
    img = image_rgb[mask].astype(np.float64)
    if ref.size == 0:
        return np.zeros(0)
    floor = ERROR_FLOOR * np.maximum(ref.mean(axis=0), 1e-300)
    return (np.abs(img - ref) / np.maximum(ref, floor)).ravel()


def error_summary(image_rgb: np.ndarray, ref_rgb: np.ndarray, mask: np.ndarray) -> dict[str, Any]:
    """rel_rmse, p99 and max over every channel, and ``channels``: the rel_rmse of R, G and B apart."""
    e = relative_errors(image_rgb, ref_rgb, mask)
    if e.size == 0:
        return {"rel_rmse": 0.0, "p99": 0.0, "max": 0.0, "pixels": 0, "channels": [0.0, 0.0, 0.0]}
    per = e.reshape(-1, 3)
    return {"rel_rmse": float(np.sqrt(np.mean(e * e))), "p99": float(np.percentile(e, 99)), "max": float(e.max()),
            "pixels": int(mask.sum()), "channels": [float(v) for v in np.sqrt(np.mean(per * per, axis=0))]}


def flicker(images: Sequence[np.ndarray], refs: Sequence[np.ndarray], masks: Sequence[np.ndarray]) -> float | None:
    """Mean relative frame-to-frame difference over pixels whose reference holds still (None for one frame)."""
    if len(images) < 2:
        return None
    values = []
    for i in range(len(images) - 1):
        r0, r1 = refs[i].astype(np.float64), refs[i + 1].astype(np.float64)
        floor = ERROR_FLOOR * max(float(r0[masks[i]].mean()) if masks[i].any() else 0.0, 1e-300)
        still = masks[i] & masks[i + 1] & np.all(np.abs(r1 - r0) <= STABLE_TOLERANCE * np.maximum(r0, floor), axis=-1)
        if not still.any():
            continue
        diff = np.abs(images[i + 1][still].astype(np.float64) - images[i][still].astype(np.float64))
        values.append(float(diff.mean() / max(float(r0[still].mean()), 1e-300)))
    return float(np.mean(values)) if values else None


def pareto_front(points: Sequence[tuple[float, float]]) -> list[bool]:
    """True where no other point is at least as good in both coordinates (cost, error) and better in one."""
    out = []
    for i, (c, e) in enumerate(points):
        dominated = any((c2 <= c and e2 <= e) and (c2 < c or e2 < e) for j, (c2, e2) in enumerate(points) if j != i)
        out.append(not dominated)
    return out


# ------------------------------------------------------------------ running the pipeline


def _dir_bytes(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _spacing_of(result: Any) -> float | None:
    manifest = getattr(result, "manifest", None) or {}
    for src in (manifest.get("settings", {}), manifest, (getattr(result, "stats", None) or {}).get("settings", {})):
        for key in ("spacing", "spacing_scene_units", "target_spacing"):
            v = src.get(key) if isinstance(src, dict) else None
            if isinstance(v, (int, float)) and v > 0:
                return float(v)
    return None


def _samples_of(result: Any) -> int:
    stats = getattr(result, "stats", None) or {}
    n = stats.get("counts", {}).get("samples")
    if n is None:
        n = (getattr(result, "manifest", None) or {}).get("counts", {}).get("points", 0)
    return int(n)


class _Runner:
    """Bakes and evaluations of one study, with their timings, through the in-process pipeline."""

    def __init__(self, stage: str, out: Path, *, spp: int, threads: int, bake_options: dict[str, Any],
                 tile_options: dict[str, Any], keep_clouds: bool, progress: Progress) -> None:
        self.stage = stage
        self.out = out
        self.spp = spp
        self.threads = threads
        self.bake_options = bake_options
        self.tile_options = tile_options
        self.keep_clouds = keep_clouds
        self.say = progress

    def bake(self, name: str, frame: float, *, spacing: float | None, samples_per_mfp: float | None,
             seed: int) -> dict[str, Any]:
        from ..bake import bake

        cloud = self.out / "clouds" / name / _frame_name(frame)
        # the sweep's seeds are offsets from the user's: wrapped into the seed range
        kwargs: dict[str, Any] = {"seed": int(seed) % SEED_SPAN, **self.bake_options}
        if spacing is not None:
            kwargs["spacing"] = float(spacing)
        elif samples_per_mfp is not None:
            kwargs["samples_per_mfp"] = float(samples_per_mfp)
        self.say(f"bake {name} frame {frame:g}" + (f" (spacing {spacing:.4g})" if spacing else ""))
        t0 = time.perf_counter()
        result = bake(self.stage, frame, cloud, **kwargs)
        bake_s = time.perf_counter() - t0
        path = Path(getattr(result, "path", cloud))
        disk = (getattr(result, "stats", None) or {}).get("disk", {}).get("bytes_on_disk") or _dir_bytes(path)
        return {"path": path, "bake_s": bake_s, "samples": _samples_of(result), "bytes_on_disk": int(disk),
                "spacing": _spacing_of(result) or spacing}

    def evaluate(self, name: str, frame: float, cloud: Path, *, disk: bool, disk_scale: float | None,
                 max_solid_angle: float | None) -> dict[str, Any]:
        from ..evaluate import evaluate_tile

        frame_dir = self.out / "frames" / name
        exr = frame_dir / f"{Path(self.stage).name.split('.')[0] or 'shot'}.{_frame_name(frame)}.exr"
        self.say(f"evaluate {name} frame {frame:g}")
        # max_error is the disk method's target: the plain evaluations keep their solid-angle criterion
        options = self.tile_options if disk else {k: v for k, v in self.tile_options.items() if k != "max_error"}
        t0 = time.perf_counter()
        evaluate_tile(self.stage, frame, cloud, 0, (1, 1), exr, spp=self.spp, disk=disk, disk_scale=disk_scale,
                      max_solid_angle=max_solid_angle, threads=self.threads,
                      stats_out=frame_dir / f"{exr.stem}.tile.json", **options)
        evaluate_s = time.perf_counter() - t0
        rgba, _ = read_exr_channels(exr, ("R", "G", "B", "A"))
        return {"exr": exr, "evaluate_s": evaluate_s, "rgba": rgba}

    def drop(self, cloud: Path) -> None:
        if not self.keep_clouds:
            shutil.rmtree(cloud, ignore_errors=True)


def _mean(xs: Sequence[float]) -> float:
    return float(sum(xs) / len(xs)) if xs else 0.0


def _frame_name(frame: float) -> str:
    """A whole frame as 4 digits (1001, 0007), a subframe by its shortest exact decimal (1001.0625):
    two frames never share a file name."""
    from ..scene.timecode import frame_label

    return f"{int(frame):04d}" if float(frame).is_integer() else frame_label(frame)


def run_study(stage_path: str | os.PathLike[str], frame: float, out_dir: str | os.PathLike[str], *,
              frames: Sequence[float] | None = None, reference_density: float = DEFAULT_REFERENCE_DENSITY,
              densities: Sequence[float] = DEFAULT_DENSITIES, disk_scales: Sequence[float] | None = None,
              max_solid_angles: Sequence[float] | None = None,
              reference_max_solid_angle: float = DEFAULT_REFERENCE_MAX_SOLID_ANGLE,
              spacing: float | None = None, samples_per_mfp: float | None = None, seed: int = 0, spp: int = 1,
              threads: int = 0, keep_clouds: bool = False, bake_options: dict[str, Any] | None = None,
              tile_options: dict[str, Any] | None = None, progress: Progress | None = None,
              disk_rule: str | None = None, max_error: float | None = None) -> dict[str, Any]:
    """Run the study and write study.json and study.html into ``out_dir``; returns the Study.1 record.

    ``disk_rule`` ("channel" or "scale", pointsss.evaluate.evaluate_tile): the disk radius rule of every
    disk-corrected evaluation (None: the integrator's default); the record's options name the rule used.
    ``max_error``: the tree error criterion's target of every disk-corrected evaluation (None: the
    integrator's 0.25); the reference keeps its own solid-angle criterion."""
    from ..integrator import DEFAULT_ALPHA_RULE
    from ..limits import check, check_disk_rule

    stage = str(stage_path)
    rule = check_disk_rule(disk_rule, "--disk-rule") if disk_rule is not None else DEFAULT_ALPHA_RULE
    tol = None if max_error is None else float(check("max_error", max_error, "--max-error"))
    if "://" not in stage and not Path(stage).exists():
        raise NotFoundError(f"stage {stage} does not exist")
    if not reference_density >= 1:
        raise InputError(f"--reference-density {reference_density:g} must be at least 1 (times denser than the base)")
    if not reference_max_solid_angle > 0:
        raise InputError(f"reference max solid angle {reference_max_solid_angle:g} must be above 0 steradians")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    say = progress or (lambda msg: None)
    all_frames = sorted({float(f) for f in (frames or [])} | {float(frame)})
    settings = sweep_settings(densities, disk_scales, max_solid_angles)
    runner = _Runner(stage, out, spp=spp, threads=threads, bake_options=dict(bake_options or {}),
                     tile_options={**(tile_options or {}), "disk_rule": rule,
                                   **({"max_error": tol} if tol is not None else {})}, keep_clouds=keep_clouds,
                     progress=say)
    main_index = all_frames.index(float(frame))

    # The base density: the bake's own (or what was asked), measured from a bake of the first frame.
    base = runner.bake("base", all_frames[0], spacing=spacing, samples_per_mfp=samples_per_mfp, seed=seed + 1)
    base_spacing = base["spacing"]
    runner.drop(base["path"])
    if not base_spacing:
        raise InputError("the bake did not record its sample spacing: pass --spacing to set the base density")
    ref_spacing = base_spacing / math.sqrt(reference_density)

    # The reference, frame by frame, with one seed (a static surface gets the same cloud every frame).
    ref_bakes, ref_evals = [], []
    for f in all_frames:
        b = runner.bake("reference", f, spacing=ref_spacing, samples_per_mfp=None, seed=seed)
        ev = runner.evaluate("reference", f, b["path"], disk=False, disk_scale=None, max_solid_angle=reference_max_solid_angle)
        runner.drop(b["path"])
        ref_bakes.append(b)
        ref_evals.append(ev)
    refs = [ev["rgba"] for ev in ref_evals]
    masks = [sss_mask(r) for r in refs]
    if not masks[main_index].any():
        raise InputError(f"the reference of frame {frame:g} shows no lit SSS pixel: check the camera, lights and materials")

    # The sweep: one bake per density and frame (each frame with its own seed), every method on it.
    results: dict[Setting, dict[str, Any]] = {}
    by_density: dict[float, list[Setting]] = {}
    for s in settings:
        by_density.setdefault(s.density, []).append(s)
    for d, group in by_density.items():
        spacing_d = ref_spacing / math.sqrt(d)
        name_d = f"density_{_fraction(d).replace('/', '_')}"
        per_frame: dict[Setting, list[dict[str, Any]]] = {s: [] for s in group}
        bakes = []
        for i, f in enumerate(all_frames):
            b = runner.bake(name_d, f, spacing=spacing_d, samples_per_mfp=None, seed=seed + 1000 + 7919 * (i + 1))
            bakes.append(b)
            for s in group:
                label = s.label.replace(" ", "_").replace("/", "_").replace("=", "")
                per_frame[s].append(runner.evaluate(label, f, b["path"], disk=s.disk, disk_scale=s.disk_scale,
                                                    max_solid_angle=s.max_solid_angle))
            runner.drop(b["path"])
        for s in group:
            evs = per_frame[s]
            images = [ev["rgba"][..., :3] for ev in evs]
            results[s] = {
                "label": s.label, "density": s.density, "spacing": float(spacing_d),
                "samples": int(round(_mean([b["samples"] for b in bakes]))), "disk": s.disk,
                "disk_scale": s.disk_scale, "max_solid_angle": s.max_solid_angle,
                "bake_s": _mean([b["bake_s"] for b in bakes]), "evaluate_s": _mean([ev["evaluate_s"] for ev in evs]),
                "bytes_on_disk": int(round(_mean([b["bytes_on_disk"] for b in bakes]))),
                "error": error_summary(images[main_index], refs[main_index][..., :3], masks[main_index]),
                "flicker": flicker(images, [r[..., :3] for r in refs], masks),
                "images": [str(ev["exr"].relative_to(out)) for ev in evs],
            }
            results[s]["total_s"] = results[s]["bake_s"] + results[s]["evaluate_s"]

    rows = [results[s] for s in settings]
    front = pareto_front([(r["total_s"], r["error"]["rel_rmse"]) for r in rows])
    for r, p in zip(rows, front):
        r["pareto"] = bool(p)
    from ..stats.record import versions

    record: dict[str, Any] = {
        "schema": "Study.1",
        "stage": stage,
        "frame": float(frame),
        "frames": all_frames,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "reference": {
            "density_factor": float(reference_density), "base_spacing": float(base_spacing), "spacing": float(ref_spacing),
            "samples": int(round(_mean([b["samples"] for b in ref_bakes]))), "disk": False,
            "max_solid_angle": float(reference_max_solid_angle), "bake_s": _mean([b["bake_s"] for b in ref_bakes]),
            "evaluate_s": _mean([ev["evaluate_s"] for ev in ref_evals]),
            "bytes_on_disk": int(round(_mean([b["bytes_on_disk"] for b in ref_bakes]))),
            "images": [str(ev["exr"].relative_to(out)) for ev in ref_evals],
        },
        "settings": rows,
        "error_definition": ERROR_DEFINITION,
        "options": {"spp": int(spp), "seed": int(seed), "threads": int(threads), "densities": [float(d) for d in densities],
                    "disk_scales": list(disk_scales) if disk_scales else None,
                    "max_solid_angles": list(max_solid_angles) if max_solid_angles else None,
                    "spacing": spacing, "samples_per_mfp": samples_per_mfp, "disk_rule": rule,
                    "max_error": tol},
        "verdict": verdict(rows),
        "versions": versions(),
    }
    validate(record, "Study", what="study record")
    write_bytes_atomic(out / STUDY_JSON, (json.dumps(record, indent=2, sort_keys=True) + "\n").encode(), ours=STUDY)
    write_bytes_atomic(out / STUDY_HTML, render_study_html(record, out).encode("utf-8"), ours=STUDY)
    return record


# ------------------------------------------------------------------ verdict


def verdict(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """At about 1/10 the samples, is the disk-corrected image within the error of the plain method at full density?"""
    plain_full = [r for r in rows if not r["disk"] and abs(r["density"] - 1.0) < 1e-9]
    if plain_full:  # the integrator's default traversal when swept, else the tightest
        plain = min(plain_full, key=lambda r: (r["max_solid_angle"] is not None, r["max_solid_angle"] or 0.0))
    disk_rows = [r for r in rows if r["disk"] and r["density"] < 1.0]
    if not plain_full or not disk_rows:
        missing = "the plain method at density 1" if not plain_full else "a disk setting below density 1"
        return {"answer": None, "text": f"VERDICT: cannot answer: the sweep has no {missing}.", "disk_setting": None,
                "plain_setting": plain_full[0]["label"] if plain_full else None, "samples_ratio": None}
    d_near = min({r["density"] for r in disk_rows}, key=lambda d: abs(math.log(d / VERDICT_FRACTION)))
    disk = min((r for r in disk_rows if r["density"] == d_near), key=lambda r: r["error"]["rel_rmse"])
    ratio = disk["samples"] / plain["samples"] if plain["samples"] else None
    within = disk["error"]["rel_rmse"] <= plain["error"]["rel_rmse"]
    de, pe = disk["error"], plain["error"]
    how = (f"{disk['error']['rel_rmse'] / pe['rel_rmse']:.2f}x its RMSE" if pe["rel_rmse"] > 0 else "")
    ratio_text = f"1/{1 / ratio:.3g}" if ratio else _fraction(d_near)
    text = (
        f"VERDICT: at {ratio_text} the samples ({disk['samples']:,} points against {plain['samples']:,}), the "
        f"disk-corrected image ({disk['label']}) has relative RMSE {100 * de['rel_rmse']:.2f} % "
        f"(99th percentile {100 * de['p99']:.2f} %, max {100 * de['max']:.1f} %) against "
        f"{100 * pe['rel_rmse']:.2f} % (99th percentile {100 * pe['p99']:.2f} %, max {100 * pe['max']:.1f} %) for the "
        f"plain method at full density: {'YES, within' if within else 'NO, not within'} its error"
        + (f" ({how})" if how else "")
        + f"; bake {disk['bake_s']:.2f} s and evaluation {disk['evaluate_s']:.2f} s against "
        f"{plain['bake_s']:.2f} s and {plain['evaluate_s']:.2f} s, {disk['bytes_on_disk'] / 1e6:.3f} MB on disk "
        f"against {plain['bytes_on_disk'] / 1e6:.3f} MB"
        + (f"; flicker {100 * disk['flicker']:.3g} % against {100 * plain['flicker']:.3g} %"
           if disk.get("flicker") is not None and plain.get("flicker") is not None else "")
        + ".")
    out = {"answer": bool(within), "text": text, "disk_setting": disk["label"], "plain_setting": plain["label"],
           "samples_ratio": ratio}
    per_channel = channel_verdict(disk, plain)
    if per_channel is not None:
        out["per_channel"] = per_channel
    return out


CHANNEL_NAMES = ("R", "G", "B")


def channel_verdict(disk: dict[str, Any], plain: dict[str, Any]) -> dict[str, Any] | None:
    """The verdict's two settings compared channel by channel: is each of R, G and B of the disk-corrected
    image within that channel's error of the plain method at full density? None for records without
    per-channel errors."""
    dc, pc = disk["error"].get("channels"), plain["error"].get("channels")
    if not dc or not pc:
        return None
    within = {name: bool(d <= p) for name, d, p in zip(CHANNEL_NAMES, dc, pc)}
    answers = " ".join(f"{n} {'YES' if within[n] else 'NO'}" for n in CHANNEL_NAMES)
    text = (f"VERDICT per channel: relative RMSE R / G / B {' / '.join(f'{100 * v:.2f}' for v in dc)} % "
            f"({disk['label']}) against {' / '.join(f'{100 * v:.2f}' for v in pc)} % ({plain['label']}): {answers}"
            + ("; every channel within its error." if all(within.values()) else
               f"; not within in {', '.join(n for n in CHANNEL_NAMES if not within[n])}."))
    return {"answer": all(within.values()), "channels": within, "text": text}


# ------------------------------------------------------------------ output

TABLE_HEADER = ["Setting", "Density", "Samples", "Bake", "Evaluate", "Total", "Disk", "Rel. RMSE", "R / G / B", "P99",
                "Max", "Flicker", "Pareto"]


def _channels_cell(error: dict[str, Any]) -> str:
    ch = error.get("channels")
    return " / ".join(f"{100 * v:.3g}" for v in ch) + " %" if ch else "-"


def table_rows(record: dict[str, Any]) -> list[list[str]]:
    ref = record["reference"]
    out = [[f"reference ({ref['density_factor']:g}x base, plain, eps={ref['max_solid_angle']:g})", "1 (ref)",
            f"{fmt_number(ref['samples'] / 1e6)} M points", f"{fmt_number(ref['bake_s'])} s",
            f"{fmt_number(ref['evaluate_s'])} s", f"{fmt_number(ref['bake_s'] + ref['evaluate_s'])} s",
            f"{fmt_number(ref['bytes_on_disk'] / 1e6)} MB", "-", "-", "-", "-", "-", ""]]
    for r in record["settings"]:
        e = r["error"]
        out.append([r["label"], _fraction(r["density"]), f"{fmt_number(r['samples'] / 1e6)} M points",
                    f"{fmt_number(r['bake_s'])} s", f"{fmt_number(r['evaluate_s'])} s", f"{fmt_number(r['total_s'])} s",
                    f"{fmt_number(r['bytes_on_disk'] / 1e6)} MB", f"{100 * e['rel_rmse']:.3g} %", _channels_cell(e),
                    f"{100 * e['p99']:.3g} %", f"{100 * e['max']:.3g} %",
                    "-" if r["flicker"] is None else f"{100 * r['flicker']:.3g} %", "yes" if r["pareto"] else ""])
    return out


def render_study_table(record: dict[str, Any], *, rich_terminal: bool | None = None, file: Any = None) -> str:
    """The study's table as plain text (returned); printed with rich on a terminal."""
    body = table_rows(record)
    text = plain_table(TABLE_HEADER, body + [[""] * len(TABLE_HEADER)]).rstrip() + "\n"
    out = file if file is not None else sys.stdout
    if rich_terminal if rich_terminal is not None else is_terminal(out):
        from rich.console import Console

        console = Console(file=out, width=max(Console(file=out).width, len(text.splitlines()[0]) + 40))
        console.print(rich_table(f"pointsss study: {record['stage']} frame {record['frame']:g}", TABLE_HEADER, body,
                                 styles=["bold" if r[-1] == "yes" else None for r in body]))
    return text


def speed_error_plot_base64(record: dict[str, Any]) -> str:
    """Error against time (log-log), plain and disk marked apart, the Pareto front drawn through its settings."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    rows = record["settings"]
    fig = Figure(figsize=(8.0, 4.2), layout="constrained")
    ax_t, ax_n = fig.subplots(1, 2)
    dens = sorted({r["density"] for r in rows})
    cmap = __import__("matplotlib").colormaps["viridis"]
    colour = {d: cmap(i / max(1, len(dens) - 1)) for i, d in enumerate(dens)}
    for ax, key, xlabel in ((ax_t, "total_s", "bake + evaluate (s)"), (ax_n, "samples", "cloud samples")):
        for r in rows:
            y = max(100 * r["error"]["rel_rmse"], 1e-6)
            ax.scatter([max(r[key], 1e-9)], [y], marker="^" if r["disk"] else "o", s=46, color=colour[r["density"]],
                       edgecolors="black" if r["pareto"] else "none", linewidths=1.2, zorder=3)
        if key == "total_s":
            front = sorted((r for r in rows if r["pareto"]), key=lambda r: r["total_s"])
            ax.step([max(r["total_s"], 1e-9) for r in front], [max(100 * r["error"]["rel_rmse"], 1e-6) for r in front],
                    where="post", color="crimson", lw=1.5, label="Pareto front", zorder=2)
        ax.set_xscale("log")
        ax.set_yscale("log")
        for axis in (ax.xaxis, ax.yaxis):
            axis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
            axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
            axis.set_minor_formatter(NullFormatter())
        ax.set_xlabel(xlabel)
        ax.set_ylabel("relative RMSE (%)")
        ax.grid(True, which="both", alpha=0.3)
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], marker="o", ls="", color="gray", label="plain"),
               Line2D([], [], marker="^", ls="", color="gray", label="disk"),
               Line2D([], [], color="crimson", label="Pareto front")]
    handles += [Line2D([], [], marker="s", ls="", color=colour[d], label=f"density {_fraction(d)}") for d in dens]
    ax_t.legend(handles=handles, fontsize=7, loc="best")
    ax_t.set_title("Speed against error")
    ax_n.set_title("Samples against error")
    return figure_base64(fig)


def _thumbs(record: dict[str, Any], base: Path) -> list[tuple[str, str, str | None]]:
    """(caption, thumbnail PNG, relative-error heat map PNG or None) of the reference and of the verdict's two
    settings, as base64, at one exposure."""
    main = record["frames"].index(record["frame"])
    picks: list[tuple[str, str]] = [("reference", record["reference"]["images"][main])]
    by_label = {r["label"]: r for r in record["settings"]}
    for key in ("plain_setting", "disk_setting"):
        label = record["verdict"].get(key)
        if label and label in by_label:
            picks.append((label, by_label[label]["images"][main]))
    loaded = []
    for caption, rel in picks:
        try:
            rgba, _ = read_exr_channels(base / rel, ("R", "G", "B", "A"))
        except Exception:  # noqa: BLE001 - a missing image only loses its thumbnail
            continue
        loaded.append((caption, rgba))
    if not loaded:
        return []
    scale = exposure_for([rgba[..., :3] for _, rgba in loaded])
    ref = loaded[0][1] if loaded[0][0] == "reference" else None
    out = []
    for caption, rgba in loaded:
        err_png = None
        if ref is not None and caption != "reference":
            mask = sss_mask(ref)
            emap = np.zeros(mask.shape)
            if mask.any():
                emap[mask] = 100 * relative_errors(rgba[..., :3], ref[..., :3], mask).reshape(-1, 3).max(axis=1)
            err_png = heat_map_base64(emap, f"{caption}: error", "relative error, worst channel (%)")
        out.append((caption, png_base64(tone_map(rgba[..., :3], scale)), err_png))
    return out


def study_html_section(record: dict[str, Any], base: Path) -> str:
    """The study as an HTML fragment (verdict, table, plot, thumbnails) for study.html and report.html."""
    v = record["verdict"]
    cls = "ok" if v["answer"] else "bad"
    rows = table_rows(record)
    parts = [f"<h2>Speed against error: {html.escape(Path(record['stage']).name)} frame {record['frame']:g}</h2>",
             f'<p class="verdict {cls}"><b>{html.escape(v["text"])}</b></p>']
    if v.get("per_channel"):
        pc = v["per_channel"]
        parts.append(f'<p class="verdict {"ok" if pc["answer"] else "bad"}">{html.escape(pc["text"])}</p>')
    parts += [
             '<p class="meta">' + html.escape(record["error_definition"]) + "</p>",
             html_table(TABLE_HEADER, rows, cls="study", row_classes=["pareto" if r[-1] == "yes" else "" for r in rows])]
    parts.append(f'<img class="plot" alt="speed against error" src="data:image/png;base64,{speed_error_plot_base64(record)}">')
    thumbs = _thumbs(record, base)
    if thumbs:
        parts.append('<div class="frames">')
        for caption, b64, err_b64 in thumbs:
            parts.append(f'<div class="frame"><div><b>{html.escape(caption)}</b></div>'
                         f'<img class="thumbnail" width="320" alt="{html.escape(caption)}" src="data:image/png;base64,{b64}">')
            if err_b64:
                parts.append(f'<img class="errormap" width="320" alt="{html.escape(caption)} error" '
                             f'src="data:image/png;base64,{err_b64}">')
            parts.append("</div>")
        parts.append("</div>")
    return "\n".join(parts)


def render_study_html(record: dict[str, Any], base: Path) -> str:
    title = f"pointsss study: {Path(record['stage']).name} frame {record['frame']:g}"
    return html_page(title, [
        f'<p class="meta">Generated {html.escape(record["created"])}; frames {", ".join(f"{f:g}" for f in record["frames"])}; '
        f'reference {record["reference"]["density_factor"]:g}x the base density (spacing {record["reference"]["spacing"]:.4g} '
        "scene units), plain method, tight tree. Highlighted rows lie on the Pareto front.</p>",
        study_html_section(record, base)], extra_css=" tr.pareto td { background: #fff6e0; } .verdict { font-size: 15px; }")


def find_study_records(root: Path) -> list[tuple[Path, dict[str, Any]]]:
    """Valid Study.1 records (study.json) under ``root``, for the report's HTML page."""
    out = []
    for path in sorted(Path(root).rglob(STUDY_JSON)):
        try:
            rec = json.loads(path.read_text())
            validate(rec, "Study", what=f"study record {path}")
        except (OSError, ValueError) as err:
            print(f"pointsss report: note: ignoring {path}: {err}", file=sys.stderr)
            continue
        out.append((path, rec))
    return out
