"""Opening a USD stage the way a pipeline expects.

- A path that exists relative to the working directory (or absolutely) is
  opened as a file; anything else is handed to USD's asset resolver, and the
  stage gets the resolver context USD makes for its own root layer.
- Every payload is loaded (``Usd.Stage.LoadAll``).
- MaterialX documents (``.mtlx`` sublayers, references, payloads) are read
  with the MaterialX library and composed from in-memory UsdShade layers
  (pointsss.scene.mtlx): usd-core has no usdMtlx plugin. The stage's root
  layer is then an anonymous copy of the file's.
- Variant selections are honoured as authored. ``variants`` overrides some for
  this process only: the selections are authored in the stage's session layer,
  never in the input layers, and nothing is saved.
"""

from __future__ import annotations

import os

from pointsss.errors import NotFoundError, StageError


def _resolve(path: str) -> str:
    from pxr import Ar

    if os.path.exists(path):
        if os.path.isdir(path):
            raise NotFoundError(f"stage {path!r} is a directory, not a USD layer")
        return os.path.abspath(path)
    resolved = str(Ar.GetResolver().Resolve(path))
    if not resolved:
        raise NotFoundError(f"stage {path!r} not found: no such file relative to {os.getcwd()!r}, "
                            "and USD's asset resolver does not resolve it")
    return path


def open_stage(path: str | os.PathLike, variants: dict[str, str] | None = None, *,
               allow_missing_assets: bool = False):
    """Open ``path`` with all payloads loaded, applying ``variants`` overrides.

    A sublayer, reference or payload whose file cannot be found or read makes
    the stage incomplete: that raises StageError naming the asset and where it
    was introduced, unless ``allow_missing_assets`` (then the problems are
    listed by composition_problems and in load_scene's ``skipped``).

    ``variants`` maps a variant set to a selection. A key ``"set"`` applies to
    every prim that has a variant set of that name; ``"/Prim/Path{set}"`` or
    ``"/Prim/Path:set"`` to one prim. Raises NotFoundError for a missing stage
    or a variant set no prim has, StageError for an unreadable layer or a
    variant name the set does not offer.
    """
    from pxr import Ar, Tf, Usd

    from pointsss.scene.mtlx import redirected_root

    path = os.fspath(path)
    if not path:
        raise NotFoundError("no stage path given")
    target = _resolve(path)
    already = _loaded_layer_identifiers()
    try:
        # .mtlx sublayers, references and payloads: MaterialX-built stand-ins (pointsss.scene.mtlx)
        root = redirected_root(target, already)
        if root is None:
            stage = Usd.Stage.Open(target, Usd.Stage.LoadAll)
        else:
            context = Ar.GetResolver().CreateDefaultContextForAsset(target)
            stage = Usd.Stage.Open(root, context, Usd.Stage.LoadAll)
        _refresh_layers(stage, already)
    except Tf.ErrorException as e:
        try:
            msg = " ".join(str(e).split())
        except UnicodeDecodeError:  # USD quotes the damaged bytes, which are not UTF-8
            msg = "USD could not parse it, and its error text is not UTF-8 either: is the file damaged?"
        raise StageError(f"cannot read stage {path!r}: {msg[:400]}") from None
    if stage is None:
        raise StageError(f"cannot read stage {path!r}: USD could not open it as a layer")
    if variants:
        apply_variants(stage, variants)
    if not allow_missing_assets:
        missing = [msg for kind, msg in composition_problems(stage) if kind == "missing asset"]
        if missing:
            more = f" (and {len(missing) - 3} more)" if len(missing) > 3 else ""
            raise StageError(f"stage {path!r} is incomplete: " + "; ".join(missing[:3]) + more
                             + ": fix the asset paths or the search path")
    return stage


def composition_problems(stage) -> list[tuple[str, str]]:
    """(kind, message) for each composition error of the stage; kind is
    "missing asset" for sublayers, references and payloads that cannot be
    opened, else "composition"."""
    out = []
    for err in stage.GetCompositionErrors():
        kind = str(getattr(err, "errorType", ""))
        missing = kind.endswith(("InvalidAssetPath", "InvalidSublayerPath", "MutedAssetPath"))
        out.append(("missing asset" if missing else "composition", " ".join(str(err).split())))
    return out


def _loaded_layer_identifiers() -> set[str]:
    """Identifiers of the layers in memory now. A layer released while the list is
    built comes back as an expired handle, whose attributes raise: it is left out."""
    from pxr import Sdf

    out = set()
    for layer in Sdf.Layer.GetLoadedLayers():
        try:
            out.add(layer.identifier)
        except Exception:  # noqa: BLE001 - Boost.Python raises its own ArgumentError on an expired handle
            continue
    return out


def _refresh_layers(stage, already: set[str]) -> None:
    """USD keeps a layer in memory while anything holds it, and a later open
    gets that copy even when the file has changed since. Layers that were
    already open, and have no unsaved edits, are reloaded (a no-op when the
    file is unchanged), so a long-lived process reads what is on disk."""
    stale = [layer for layer in stage.GetUsedLayers()
             if layer.identifier in already and not layer.anonymous and not layer.dirty]
    if stale:
        from pxr import Sdf

        Sdf.Layer.ReloadLayers(set(stale))


def _parse_variant_key(key: str) -> tuple[str | None, str]:
    if key.startswith("/"):
        if key.endswith("}") and "{" in key:
            prim, vset = key[:-1].split("{", 1)
            return prim, vset
        if ":" in key:
            prim, vset = key.rsplit(":", 1)
            return prim, vset
        raise StageError(f"variant override {key!r}: give '/Prim/Path{{set}}', '/Prim/Path:set' or a bare set name")
    return None, key


def apply_variants(stage, variants: dict[str, str]) -> None:
    """Author variant selections in the session layer (see open_stage)."""
    from pxr import Usd

    with Usd.EditContext(stage, stage.GetSessionLayer()):
        for key, name in variants.items():
            prim_path, vset_name = _parse_variant_key(str(key))
            name = str(name)
            if prim_path is not None:
                prim = stage.GetPrimAtPath(prim_path)
                if not prim:
                    raise NotFoundError(f"variant override {key}={name}: no prim {prim_path!r} on the stage")
                if not prim.GetVariantSets().HasVariantSet(vset_name):
                    have = prim.GetVariantSets().GetNames()
                    raise NotFoundError(f"variant override {key}={name}: prim {prim_path} has no variant set "
                                        f"{vset_name!r} (it has {have})")
                _select(prim, vset_name, name, key)
                continue
            hits = 0
            # a selection can bring in prims with more variant sets: repeat until nothing changes
            done: set[str] = set()
            for _ in range(8):
                changed = False
                for prim in stage.Traverse(Usd.TraverseInstanceProxies(Usd.PrimAllPrimsPredicate)):
                    if prim.IsInstanceProxy():
                        continue
                    p = str(prim.GetPath())
                    if p in done or not prim.HasVariantSets():
                        continue
                    if prim.GetVariantSets().HasVariantSet(vset_name):
                        done.add(p)
                        _select(prim, vset_name, name, key)
                        hits += 1
                        changed = True
                if not changed:
                    break
            if hits == 0:
                raise NotFoundError(f"variant override {key}={name}: no prim on the stage has a variant set "
                                    f"named {vset_name!r}")


def _select(prim, vset_name: str, name: str, key: str) -> None:
    vset = prim.GetVariantSets().GetVariantSet(vset_name)
    options = list(vset.GetVariantNames())
    if name not in options:
        raise StageError(f"variant override {key}={name}: set {vset_name!r} on {prim.GetPath()} offers {options}")
    vset.SetVariantSelection(name)
