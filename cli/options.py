"""The options bake, evaluate, render, submit (and study) share, each defined once.

Each ``add_*`` function adds one group of options to a parser; each ``*_values``
function turns the parsed options into the keyword arguments of the library
(``pointsss.bake.bake``, ``pointsss.shot.render.render``, the farm job's
settings). An option a command does not take is absent from its namespace, so
the ``*_values`` functions read what is there.

Defaults are None (not given): the library's default then applies, and a farm
job or a resume record carries only what was asked for. The help says what the
default is.
"""

from __future__ import annotations

import argparse
from typing import Any

from pointsss import limits
from pointsss.farm.job import PURPOSES


def variant_arg(text: str) -> tuple[str, str]:
    """``SET=NAME`` (or ``/Prim{set}=NAME``) -> (SET, NAME)."""
    key, sep, value = text.partition("=")
    if not sep or not key or not value:
        raise argparse.ArgumentTypeError(f"--variant takes SET=NAME (or /Prim{{set}}=NAME), got {text!r}")
    return key, value


def add_camera_options(p: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """--camera and --resolution (every command that opens the shot's camera)."""
    p.add_argument("--camera", default=None, metavar="PATH",
                   help="camera prim (default: the stage's render settings' camera); bake culls with it")
    p.add_argument("--resolution", type=limits.resolution_arg(), default=None, metavar="WxH",
                   help="image size (default: the stage's render settings'); bake: the culling camera's aspect ratio")


def add_scene_options(p: argparse.ArgumentParser) -> None:
    """How the shot is read: variant overrides, purposes, subdivision, the camera and the image size."""
    g = p.add_argument_group("scene")
    g.add_argument("--variant", action="append", type=variant_arg, default=None, metavar="SET=NAME",
                   help="override a variant selection (repeatable); evaluation reads the stage as the bake did")
    g.add_argument("--purpose", action="append", choices=PURPOSES, default=None,
                   help="purposes to bake (repeatable; default: default and render)")
    g.add_argument("--subdiv-level", type=limits.arg("subdiv_level"), default=None, metavar="L",
                   help="refinement level of subdivision meshes (default: by the sample spacing)")
    add_camera_options(g)


def add_bake_options(p: argparse.ArgumentParser) -> None:
    """The cloud's density, seed and lighting, and what the bake keeps or refuses."""
    g = p.add_argument_group("bake")
    add_density_options(g)
    add_bake_flags(g)


def add_density_options(g: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """--spacing | --samples-per-mfp, and --seed."""
    density = g.add_mutually_exclusive_group()
    density.add_argument("--spacing", type=limits.arg("spacing"), default=None, metavar="S",
                         help="target sample spacing, scene units")
    density.add_argument("--samples-per-mfp", type=limits.arg("samples_per_mfp"), default=None, metavar="K",
                         help="samples per mean free path: each group's spacing = its shortest mfp / K (default 1; "
                              "instead of --spacing)")
    g.add_argument("--seed", type=limits.arg("seed"), default=None, help="sampling seed (default 0)")


def add_bake_flags(g: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """--light-samples, --no-cull, --no-camera-cap, --strict-geometry and --sampling."""
    g.add_argument("--light-samples", type=limits.arg("light_samples"), default=None,
                   help="samples per area/dome light (default 16)")
    g.add_argument("--no-cull", action="store_true", default=False, help="keep samples the camera cannot see")
    g.add_argument("--no-camera-cap", action="store_true", default=False,
                   help="sample every group at its material's density even where it is finer than half a pixel "
                        "of the camera (default: capped; docs/defaults.md)")
    g.add_argument("--strict-geometry", action="store_true", default=False,
                   help="fail on any degenerate triangle of an SSS mesh, and on any bad face (NaN point, index "
                        "out of range, bad vertex count) of any mesh (default: drop them with a warning)")
    g.add_argument("--sampling", choices=("stratified", "elimination"), default=None,
                   help="surface sampler: 'stratified' (per-triangle lattices, the default) or 'elimination' "
                        "(blue noise over the whole group by weighted sample elimination; lower error on smooth "
                        "light, a slower bake; docs/defaults.md)")


def add_shading_options(p: argparse.ArgumentParser) -> None:
    """The integrator's settings and the camera samples."""
    g = p.add_argument_group("shading")
    add_spp_option(g)
    g.add_argument("--disk", dest="disk", action="store_true", default=None,
                   help="disk-corrected integrator (the default)")
    g.add_argument("--no-disk", dest="disk", action="store_false", help="the plain hierarchical sum instead")
    g.add_argument("--disk-scale", type=limits.arg("disk_scale"), default=None, metavar="S",
                   help="disk radius = S x distance to the k-th neighbour (default: the core's)")
    g.add_argument("--k", type=limits.arg("k"), default=None, help="neighbours that set the disk radius (default 10)")
    g.add_argument("--max-solid-angle", type=limits.arg("max_solid_angle"), default=None, metavar="E",
                   help="use the solid-angle tree criterion, a node standing for its points when area / "
                        "distance^2 < E steradians (default: the error criterion, max_error 0.25, which follows "
                        "the cloud's density; the plain method keeps 0.3 sr; docs/defaults.md)")
    add_disk_rule_option(g)
    add_max_error_option(g)
    g.add_argument("--edge-samples", type=limits.arg("edge_samples"), default=None, metavar="N",
                   help="light-model points per side of a disk's chord that places a hard shadow's edge, correcting "
                        "the local term's constant-E assumption (default 10; 0 turns the correction off)")


def add_disk_rule_option(g: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    g.add_argument("--disk-rule", choices=limits.DISK_RULES, default=None,
                   help="disk radius per channel: 'channel' (each channel its own, from its mean free path; the "
                        "default) or 'scale' (one radius, disk scale x the density's scale, for every channel: "
                        "a cheaper integrator; docs/defaults.md)")


def add_max_error_option(g: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    g.add_argument("--max-error", type=limits.arg("max_error"), default=None, metavar="X",
                   help="the tree's error criterion: a node stands for its points when its bound on the error is "
                        "within X of the exitance, scaled by the density (0..1, default 0.25; smaller is more exact "
                        "and dearer; docs/defaults.md)")


def add_spp_option(g: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    g.add_argument("--spp", type=limits.arg("spp"), default=None,
                   help="camera samples per pixel, stratified, box filter (default 1)")


def add_service_options(p: argparse.ArgumentParser) -> None:
    """How a client reaches running services: the shared secret and the TLS CA."""
    g = p.add_argument_group("services")
    g.add_argument("--token-file", default=None, metavar="FILE",
                   help="file holding the shared secret the services ask for (first line; default: $POINTSSS_TOKEN)")
    g.add_argument("--tls-ca", default=None, metavar="CA.pem",
                   help="CA file of the services' TLS certificate ('' for the system roots; default: no TLS)")


# --------------------------------------------------------------------------- values

def camera_values(args: argparse.Namespace) -> dict[str, Any]:
    return {"camera": getattr(args, "camera", None), "resolution": getattr(args, "resolution", None)}


def scene_values(args: argparse.Namespace) -> dict[str, Any]:
    """variants, purposes and subdiv_level as the bake takes them (None: not given)."""
    return {"variants": dict(args.variant) if args.variant else None,
            "purposes": list(args.purpose) if args.purpose else None,
            "subdiv_level": args.subdiv_level}


def bake_values(args: argparse.Namespace) -> dict[str, Any]:
    """The bake's keywords from the bake options; the flags only when given."""
    return {"spacing": args.spacing, "samples_per_mfp": args.samples_per_mfp, "seed": args.seed,
            **bake_flag_values(args)}


def bake_flag_values(args: argparse.Namespace) -> dict[str, Any]:
    return {"light_samples": args.light_samples,
            "cull": False if args.no_cull else None,
            "camera_cap": False if args.no_camera_cap else None,
            "strict_geometry": True if args.strict_geometry else None,
            "sampling_method": args.sampling}


def shading_values(args: argparse.Namespace) -> dict[str, Any]:
    return {"spp": args.spp, "disk": args.disk, "disk_scale": args.disk_scale, "k": args.k,
            "max_solid_angle": args.max_solid_angle, "edge_samples": args.edge_samples,
            "disk_rule": args.disk_rule, "max_error": args.max_error}


def given(values: dict[str, Any]) -> dict[str, Any]:
    """Only the values given (not None)."""
    return {k: v for k, v in values.items() if v is not None}


def service_token(args: argparse.Namespace) -> str | None:
    """The shared secret: --token-file's first line, else $POINTSSS_TOKEN (services.auth.load_token)."""
    from pointsss.services.auth import load_token

    return load_token(args.token_file)
