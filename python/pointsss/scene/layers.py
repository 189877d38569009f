"""Opening a stage whose every file must lie inside given folders.

``open_confined_stage(path, roots)`` walks the layer graph of the stage with
Sdf before anything is composed: a layer is opened only once its resolved
real path (symlinks followed) lies inside one of ``roots`` and is a regular
file. The walk follows sublayers, references, payloads (in every variant) and
value clips (asset lists, manifests and templates), and checks every
asset-valued attribute (texture files and the like: defaults and time
samples) and every other external file a layer names. Only then is the stage
composed from the layers already opened, and every layer the composition used
is checked once more.

A file outside the roots is refused with PermissionDeniedError, which names
the asset path as authored and the layer that authors it (never where a link
leads, nor whether such a file exists); a FIFO, device or folder where a
layer should be, with InputError, before it is opened. A missing layer inside
the roots is left to the composition to report (see ``open_stage``).
"""

from __future__ import annotations

import os
import re
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

from pointsss.errors import InputError, NotFoundError, PermissionDeniedError, StageError

# legacy clip metadata, before the "clips" dictionary
_LEGACY_CLIP_FIELDS = ("clipAssetPaths", "clipManifestAssetPath", "clipTemplateAssetPath")
_URI_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]+:")


@dataclass
class ConfinedStage:
    """A composed stage and the layers it was checked with (kept open while held)."""

    stage: Any
    layers: list[Any] = field(default_factory=list)
    assets: list[str] = field(default_factory=list)


def _inside(real: Path, roots: list[Path]) -> bool:
    return any(real == r or real.is_relative_to(r) for r in roots)


def _show(text: str, limit: int = 200) -> str:
    return repr(text) if len(text) <= limit else f"{text[:limit]!r}..."


class _Walk:
    def __init__(self, roots: list[Path]) -> None:
        self.roots = roots
        self.layers: dict[str, Any] = {}
        self.assets: set[str] = set()
        self.queue: list[tuple[str, str, str]] = []

    # -- naming things in errors without saying where links lead
    def _name(self, layer: Any) -> str:
        real = Path(layer.realPath) if layer.realPath else None
        if real is not None:
            for root in self.roots:
                if real == root or real.is_relative_to(root):
                    return str(real.relative_to(root)) or real.name
        return layer.identifier

    def _deny(self, what: str, authored: str, why: str = "lies outside the roots this service may use") -> PermissionDeniedError:
        return PermissionDeniedError(f"the {what} is {_show(authored)}, which {why} ({', '.join(map(str, self.roots))}): "
                                     "keep every layer and asset of the stage inside them, or start the "
                                     "server with another --root")

    def check(self, identifier: str, what: str, authored: str, *, layer: bool) -> str | None:
        """The resolved path of ``identifier`` once it is known to be allowed; None when it resolves to nothing."""
        from pxr import Ar, Sdf

        if authored.lstrip().startswith("`"):
            raise self._deny(what, authored, "is a variable expression, which cannot be checked against the roots")
        path, _args = Sdf.Layer.SplitIdentifier(identifier)
        if Ar.IsPackageRelativePath(path):
            path = Ar.SplitPackageRelativePathOuter(path)[0]
        resolved = str(Ar.GetResolver().Resolve(path)) if path else ""
        candidates = [p for p in (path if os.path.isabs(path) else "", resolved) if p]
        if not candidates:
            if _URI_SCHEME.match(path) and not os.path.isabs(path):
                raise self._deny(what, authored, "is not a file path")
            return None  # not found anywhere: nothing will be read
        for candidate in candidates:
            if not _inside(Path(os.path.realpath(candidate)), self.roots):
                raise self._deny(what, authored)
        if not resolved:
            return None
        if layer:
            try:
                mode = os.stat(resolved).st_mode
            except OSError:
                return None
            if not stat.S_ISREG(mode):
                raise InputError(f"the {what} is {_show(authored)}, which is not a regular file (a folder, FIFO "
                                 "or device): a layer must be a file")
        return resolved

    # -- the walk
    def add_layer(self, identifier: str, what: str, authored: str) -> None:
        self.queue.append((identifier, what, authored))

    def run(self) -> None:
        from pxr import Sdf, Tf

        from .mtlx import is_mtlx

        while self.queue:
            identifier, what, authored = self.queue.pop(0)
            resolved = self.check(identifier, what, authored, layer=True)
            if resolved is None:
                continue
            key = os.path.realpath(resolved)
            if key in self.layers or key in self.assets:
                continue
            if is_mtlx(identifier):
                # a MaterialX document: pointsss reads it itself (pointsss.scene.mtlx), USD has no file
                # format for it; checked against the roots like any file the stage reads
                self.assets.add(resolved)
                continue
            try:
                layer = Sdf.Layer.Find(identifier)
                if layer is not None and not layer.dirty:
                    layer.Reload()  # a long-lived process holds it: check what is on disk now
                else:
                    layer = Sdf.Layer.FindOrOpen(identifier)
            except Tf.ErrorException as err:
                msg = " ".join(str(err).split())[:400]
                raise StageError(f"cannot read the {what}, {_show(authored)}: {msg}") from None
            if layer is None:
                raise StageError(f"cannot read the {what}, {_show(authored)}: USD could not open it as a layer")
            self.layers[key] = layer
            self._follow(layer)

    def _follow(self, layer: Any) -> None:
        name = self._name(layer)
        specs = _specs(layer)
        for sub in layer.subLayerPaths:
            self.add_layer(layer.ComputeAbsolutePath(sub), f"sublayer of {name}", sub)
        for kind, spec_path, asset in _prim_arcs(layer, specs):
            self.add_layer(layer.ComputeAbsolutePath(asset), f"{kind} on {spec_path} in {name}", asset)
        for spec_path, template in _clip_templates(layer, specs):
            self._template(layer, spec_path, template, name)
        for asset in layer.GetCompositionAssetDependencies():  # anything the lists above missed
            self.add_layer(layer.ComputeAbsolutePath(asset), f"composition arc in {name}", asset)
        self.check_asset_values(layer, specs, name)
        for asset in layer.GetExternalAssetDependencies():
            resolved = self.check(layer.ComputeAbsolutePath(asset), f"external file of {name}", asset, layer=False)
            if resolved:
                self.assets.add(resolved)

    def check_asset_values(self, layer: Any, specs: list[Any], name: str) -> None:
        """Every asset-valued attribute of ``layer``; a ``<UDIM>`` pattern, each tile on disk."""
        from .inputs import udim_tiles
        from .inputs import UDIM_TOKEN

        for spec_path, asset in _asset_values(layer, specs):
            anchored = layer.ComputeAbsolutePath(asset)
            what = f"asset on {spec_path} in {name}"
            resolved = self.check(anchored, what, asset, layer=False)
            if resolved:
                self.assets.add(resolved)
            for number, tile in udim_tiles(anchored) if UDIM_TOKEN in anchored else ():
                # a tile may be a link of its own: each is checked as the file it is
                resolved = self.check(tile, what, asset.replace(UDIM_TOKEN, number), layer=False)
                if resolved:
                    self.assets.add(resolved)

    def check_stand_ins(self, stage: Any) -> None:
        """The texture files of the layers built from .mtlx documents, and the documents those read
        through xi:include: the walk saw the documents only as files."""
        from .mtlx import included_documents, is_mtlx, stand_in_origin

        for used in stage.GetUsedLayers():
            origin = stand_in_origin(used)
            if not (used.anonymous and origin and is_mtlx(origin)):
                continue
            name = self._name_of_file(origin)
            self.check_asset_values(used, _specs(used), name)
            for doc in included_documents(origin):
                resolved = self.check(doc, f"xi:include of {name}", doc, layer=False)
                if resolved:
                    self.assets.add(resolved)

    def _name_of_file(self, path: str) -> str:
        real = Path(os.path.realpath(path))
        for root in self.roots:
            if real == root or real.is_relative_to(root):
                return str(real.relative_to(root)) or real.name
        return os.path.basename(path)

    def _template(self, layer: Any, spec_path: str, template: str, name: str) -> None:
        """Template clips: the folder of the template must be inside, and each file it matches is walked."""
        what = f"clip template on {spec_path} in {name}"
        anchored = layer.ComputeAbsolutePath(template)
        folder = os.path.dirname(anchored)
        if template.lstrip().startswith("`") or not os.path.isabs(folder):
            raise self._deny(what, template, "cannot be checked against the roots")
        if not _inside(Path(os.path.realpath(folder)), self.roots):
            raise self._deny(what, template)
        pattern = re.compile("^" + re.sub(r"(#+)(\\\.#+)?", r"\\d+(\\.\\d+)?", re.escape(os.path.basename(anchored)))
                             + "$")
        try:
            names = sorted(e.name for e in os.scandir(folder) if pattern.match(e.name))
        except OSError:
            return
        for match in names:
            self.add_layer(os.path.join(folder, match), what, template)


def _specs(layer: Any) -> list[Any]:
    """The paths of every spec of ``layer`` (variants included)."""
    paths: list[Any] = []
    layer.Traverse(layer.pseudoRoot.path, paths.append)
    return paths


def _prim_specs(layer: Any, specs: list[Any]) -> Iterator[tuple[Any, Any]]:
    """(path, prim spec) of the prim and variant specs among ``specs``."""
    for path in specs:
        if path.IsPrimPath() or path.IsPrimVariantSelectionPath():
            spec = layer.GetPrimAtPath(path)
            if spec is not None:
                yield path, spec


def _prim_arcs(layer: Any, specs: list[Any]) -> Iterator[tuple[str, str, str]]:
    """("reference" | "payload" | "clip" | "clip manifest", prim path, asset path) authored in ``layer``."""
    for path, spec in _prim_specs(layer, specs):
        for kind, listop in (("reference", spec.referenceList), ("payload", spec.payloadList)):
            for item in _list_items(listop):
                if item.assetPath:
                    yield kind, str(path), item.assetPath
        for kind, asset in _clip_assets(spec):
            yield kind, str(path), asset


def _list_items(listop: Any) -> Iterable[Any]:
    items: list[Any] = []
    for name in ("explicitItems", "addedItems", "prependedItems", "appendedItems", "orderedItems"):
        items.extend(getattr(listop, name, []) or [])
    return items


def _clip_sets(spec: Any) -> Iterator[dict[str, Any]]:
    if spec.HasInfo("clips"):
        for value in dict(spec.GetInfo("clips")).values():
            if isinstance(value, dict):
                yield value
    legacy = {f: spec.GetInfo(f) for f in _LEGACY_CLIP_FIELDS if spec.HasInfo(f)}
    if legacy:
        yield {"assetPaths": legacy.get("clipAssetPaths", []),
               "manifestAssetPath": legacy.get("clipManifestAssetPath"),
               "templateAssetPath": legacy.get("clipTemplateAssetPath")}


def _asset_text(value: Any) -> str:
    return str(getattr(value, "path", value) or "")


def _clip_assets(spec: Any) -> Iterator[tuple[str, str]]:
    for clip_set in _clip_sets(spec):
        for asset in clip_set.get("assetPaths") or []:
            if _asset_text(asset):
                yield "clip", _asset_text(asset)
        manifest = _asset_text(clip_set.get("manifestAssetPath"))
        if manifest:
            yield "clip manifest", manifest


def _clip_templates(layer: Any, specs: list[Any]) -> Iterator[tuple[str, str]]:
    for path, spec in _prim_specs(layer, specs):
        for clip_set in _clip_sets(spec):
            template = _asset_text(clip_set.get("templateAssetPath"))
            if template:
                yield str(path), template


def _asset_values(layer: Any, specs: list[Any]) -> Iterator[tuple[str, str]]:
    """(attribute path, asset path) for each asset-valued default and time sample in ``layer``."""
    from pxr import Sdf

    asset_types = {Sdf.ValueTypeNames.Asset, Sdf.ValueTypeNames.AssetArray}
    for path in specs:
        if not path.IsPropertyPath():
            continue
        spec = layer.GetAttributeAtPath(path)
        if spec is None or spec.typeName not in asset_types:
            continue
        values = [spec.default] if spec.HasDefaultValue() else []
        values += [layer.QueryTimeSample(path, t) for t in layer.ListTimeSamplesForPath(path)]
        for value in values:
            items = [value] if isinstance(value, (str, Sdf.AssetPath)) else list(value or [])
            for item in items:
                text = _asset_text(item)
                if text:
                    yield str(path), text


def prepare_usd() -> None:
    """Load USD, its plug-in registry, its asset resolver and the usda format once, in this thread.

    A server calls it before it takes calls: its first calls then find USD
    ready instead of initialising it at once from several threads (USD's
    plug-in loading and resolver set-up take their own locks while Python
    threads hold or wait for the GIL), and the first call does not pay the
    import. Calling it again costs nothing."""
    from pxr import Ar, Plug, Sdf, Usd

    Plug.Registry().GetAllPlugins()
    Ar.GetResolver()
    layer = Sdf.Layer.CreateAnonymous(".usda")
    layer.ImportFromString("#usda 1.0\ndef Xform \"warm\" {}\n")
    Usd.Stage.Open(layer).GetPrimAtPath("/warm")


def open_confined_stage(path: str | os.PathLike[str], roots: Iterable[str | os.PathLike[str]]) -> ConfinedStage:
    """Check every layer and asset of the stage ``path`` against ``roots``, then compose it.

    ``roots`` are folders; symlinks in them and in every path are resolved
    before the check. Raises PermissionDeniedError for anything outside,
    InputError for a layer that is not a regular file, NotFoundError when the
    stage itself does not exist, StageError when a layer cannot be parsed.
    """
    from pxr import Ar, Usd

    from .mtlx import is_mtlx, redirected_root

    real_roots = [Path(os.path.realpath(r)) for r in roots]
    text = os.fspath(path)
    walk = _Walk(real_roots)
    identifier = os.path.abspath(text)
    if not _inside(Path(os.path.realpath(identifier)), real_roots):
        raise walk._deny("stage", text)
    if not os.path.lexists(identifier):
        raise NotFoundError(f"stage {_show(text)} does not exist")
    context = Ar.GetResolver().CreateDefaultContextForAsset(identifier)
    with Ar.ResolverContextBinder(context):
        walk.add_layer(identifier, "stage", text)
        walk.run()
        root = next(iter(walk.layers.values()), None)
        if root is None:
            raise NotFoundError(f"stage {_show(text)} does not exist")
        # .mtlx sublayers, references and payloads (checked above as files): their MaterialX-built
        # stand-ins, as pointsss.scene.stage opens them
        stand_in = redirected_root(identifier) if any(is_mtlx(a) for a in walk.assets) else None
        stage = Usd.Stage.Open(root if stand_in is None else stand_in, context, Usd.Stage.LoadAll)
        walk.check_stand_ins(stage)
    for used in stage.GetUsedLayers():
        if used.anonymous:
            continue
        if not (used.realPath and _inside(Path(os.path.realpath(used.realPath)), real_roots)):
            raise PermissionDeniedError(f"stage {_show(text)} composes a layer from outside the roots this "
                                        f"service may use ({', '.join(map(str, real_roots))})")
    return ConfinedStage(stage, list(walk.layers.values()), sorted(walk.assets))
