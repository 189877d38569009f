"""MaterialX documents (.mtlx) on a USD stage, without usd-core's usdMtlx plugin.

The usd-core wheel has no MaterialX file-format plugin, so a sublayer,
reference or payload of a ``.mtlx`` file does not compose. pointsss reads each
such document with the MaterialX library and builds the equivalent UsdShade
network in an anonymous layer, in usdMtlx's layout:

    /MaterialX                              (the layer's defaultPrim)
    /MaterialX/Materials/<material>         UsdShade.Material, outputs:mtlx:surface
    /MaterialX/Materials/<material>/<node>  the shader node (info:id = its nodedef, typed inputs)
                                            and the document-level nodes that feed it
    /MaterialX/Materials/<material>/<graph> a NodeGraph referencing /MaterialX/NodeGraphs/<graph>
    /MaterialX/NodeGraphs/<graph>           the document's node graphs, nodes, connections, outputs

The layers that name a ``.mtlx`` (and every layer on the way to them from the
root) are copied into anonymous layers whose ``.mtlx`` asset paths point at
the built layers; every other relative asset path of a copy is anchored to
the original layer's location, so it resolves as before. The user's files
are only read. ``stand_in_origin`` gives the file each stand-in layer came
from, so that a stage's content hash is the hash of the files on disk.
"""

from __future__ import annotations

import functools
import os
import threading
from typing import Any

from pointsss.errors import StageError

MTLX_EXTENSION = ".mtlx"
ROOT = "/MaterialX"
# MaterialX shader-type inputs of a material node -> the UsdShade material output
MATERIAL_OUTPUTS = {"surfaceshader": "mtlx:surface", "displacementshader": "mtlx:displacement",
                    "volumeshader": "mtlx:volume"}

# anonymous layer identifier -> the file it stands in for
_ORIGINS: dict[str, str] = {}
# .mtlx document -> the other documents it read through xi:include, when it was last read
_INCLUDES: dict[str, list[str]] = {}
# root stand-in identifier -> the other stand-ins its stage may compose. A stage holds its root
# layer but only the layers it has composed so far: a variant switched later may need another.
_HELD: dict[str, list[Any]] = {}
_LOCK = threading.Lock()  # services open stages from several threads


def _mx():
    import MaterialX as mx

    return mx


_LIBRARY: list[Any] = []  # the one standard library document, kept alive for the process
_LIBRARY_LOCK = threading.RLock()  # MaterialX documents are not safe to read from several threads at once


def standard_library():
    """MaterialX's data libraries (stdlib, pbrlib, bxdf, ...) as shipped in the package,
    loaded once per process (under a lock: services read materials from several threads)."""
    with _LIBRARY_LOCK:
        if not _LIBRARY:
            mx = _mx()
            lib = mx.createDocument()
            package = os.path.dirname(os.path.abspath(mx.__file__))
            mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.FileSearchPath(package), lib)
            _LIBRARY.append(lib)
        return _LIBRARY[0]


@functools.lru_cache(maxsize=None)
def nodedef_defaults(nodedef: str) -> dict[str, Any]:
    """Input name -> default value (float, or a tuple for vectors and colours)
    of the MaterialX node definition ``nodedef`` (e.g.
    ``ND_standard_surface_surfaceshader``), inherited inputs included."""
    lib = standard_library()  # held while its elements are read: an element does not keep its document
    with _LIBRARY_LOCK:
        nd = lib.getNodeDef(nodedef)
        if nd is None:
            raise KeyError(f"MaterialX's standard library has no node definition {nodedef!r}")
        out: dict[str, Any] = {}
        for inp in nd.getActiveInputs():
            v = inp.getValue()
            if v is not None:
                out[inp.getName()] = _python_value(v)
    return out


def _python_value(v):
    if hasattr(v, "asTuple"):
        return tuple(float(x) for x in v.asTuple())
    return v


def is_mtlx(asset_path: str) -> bool:
    return str(asset_path).lower().endswith(MTLX_EXTENSION)


def stand_in_origin(layer) -> str | None:
    """The file an anonymous layer made here stands in for, or None."""
    return _ORIGINS.get(layer.identifier)


def included_documents(path: str) -> list[str]:
    """The documents the .mtlx at ``path`` read through ``xi:include`` when its stand-in was built
    (absolute paths, sorted); [] for a file that is not such a document."""
    return list(_INCLUDES.get(path, ()))


def _includes_of(doc, path: str) -> list[str]:
    """The files other than ``path`` whose elements ``doc`` holds (MaterialX records each element's
    source file; the standard library is a separate document, so it is not among them)."""
    folder = os.path.dirname(path)
    uris = {os.path.normpath(os.path.join(folder, u)) for u in doc.getReferencedSourceUris() if u}
    return sorted(u for u in uris if u != os.path.normpath(path))


# ---------------------------------------------------------------------------
# reading a document


def read_document(path: str):
    """The MaterialX document at ``path`` and the names of its own node graphs
    (the standard library's are not part of it); the StageError for a file
    MaterialX cannot read names the file and gives MaterialX's message."""
    mx = _mx()
    doc = mx.createDocument()
    try:
        mx.readFromXmlFile(doc, path)
    except Exception as e:  # noqa: BLE001 - MaterialX raises its own exception types
        text = " ".join(str(e).split()) or type(e).__name__
        raise StageError(f"MaterialX document {path!r} cannot be read: {text}") from None
    graphs = [g.getName() for g in doc.getNodeGraphs() if not g.hasNodeDefString()]
    doc.setDataLibrary(standard_library())  # for the nodedefs of the document's nodes
    return doc, graphs


def _sdf_type(mx_type: str):
    from pxr import Sdf

    t = Sdf.ValueTypeNames
    return {"float": t.Float, "integer": t.Int, "boolean": t.Bool, "string": t.String, "filename": t.Asset,
            "color3": t.Color3f, "color4": t.Color4f, "vector2": t.Float2, "vector3": t.Float3,
            "vector4": t.Float4, "matrix33": t.Matrix3d, "matrix44": t.Matrix4d, "floatarray": t.FloatArray,
            "integerarray": t.IntArray, "stringarray": t.StringArray}.get(mx_type, t.Token)


def _usd_value(inp, mx_type: str, folder: str):
    from pxr import Gf, Sdf

    if mx_type == "filename":
        text = inp.getResolvedValueString()
        if not text:
            return None
        if not os.path.isabs(text) and "://" not in text:
            text = os.path.normpath(os.path.join(folder, text))
        return Sdf.AssetPath(text)
    v = inp.getValue()
    if v is None:
        return None
    v = _python_value(v)
    if mx_type == "matrix33":
        return Gf.Matrix3d(*v)
    if mx_type == "matrix44":
        return Gf.Matrix4d(*v)
    return v


def _set_colorspace(inp, usd_input) -> None:
    """A file input's colour space (its own or inherited from the document) as the attribute's
    ``colorSpace`` metadata, as usdMtlx writes it."""
    if inp.getType() != "filename":
        return
    cs = inp.getActiveColorSpace()
    if cs:
        usd_input.GetAttr().SetColorSpace(cs)


def _name(text: str) -> str:
    from pxr import Tf

    return Tf.MakeValidIdentifier(str(text))


class _Builder:
    """Writes one document's materials and node graphs into an Sdf layer."""

    def __init__(self, doc, graphs: list[str], path: str, layer) -> None:
        from pxr import Usd

        self.doc = doc
        self.graphs = graphs
        self.folder = os.path.dirname(os.path.abspath(path))
        self.stage = Usd.Stage.Open(layer)

    def build(self) -> None:
        from pxr import UsdGeom

        root = UsdGeom.Scope.Define(self.stage, ROOT).GetPrim()
        self.stage.GetRootLayer().defaultPrim = root.GetName()
        UsdGeom.Scope.Define(self.stage, ROOT + "/Materials")
        graphs = [self.doc.getNodeGraph(name) for name in self.graphs]
        if graphs:
            UsdGeom.Scope.Define(self.stage, ROOT + "/NodeGraphs")
        for g in graphs:
            self._graph(g, f"{ROOT}/NodeGraphs/{_name(g.getName())}")
        for m in self.doc.getMaterialNodes():
            self._material(m)

    def _shader_id(self, node) -> str:
        nd = node.getNodeDef()
        return nd.getName() if nd is not None else f"ND_{node.getCategory()}_{node.getType()}"

    def _shader(self, node, prim_path: str, connect) -> Any:
        """A UsdShade.Shader for a MaterialX node; ``connect(inp, usd_input)`` wires its connections."""
        from pxr import Sdf, UsdShade

        sh = UsdShade.Shader.Define(self.stage, prim_path)
        sh.CreateIdAttr(self._shader_id(node))
        for inp in node.getInputs():
            mx_type = inp.getType()
            usd_in = sh.CreateInput(_name(inp.getName()), _sdf_type(mx_type))
            value = _usd_value(inp, mx_type, self.folder)
            if value is not None:
                usd_in.Set(value)
            _set_colorspace(inp, usd_in)
            connect(inp, usd_in)
        if node.getType() == "multioutput":
            nd = node.getNodeDef()
            for out in (nd.getActiveOutputs() if nd is not None else node.getOutputs()):
                sh.CreateOutput(_name(out.getName()), _sdf_type(out.getType()))
        else:
            sh.CreateOutput("out", _sdf_type(node.getType()) if node.getType() not in MATERIAL_OUTPUTS
                            else Sdf.ValueTypeNames.Token)
        return sh

    def _graph(self, graph, path: str) -> None:
        """A node graph: its interface inputs, nodes, connections and outputs."""
        from pxr import Sdf, UsdShade

        ng = UsdShade.NodeGraph.Define(self.stage, path)
        for inp in graph.getInputs():
            gi = ng.CreateInput(_name(inp.getName()), _sdf_type(inp.getType()))
            value = _usd_value(inp, inp.getType(), self.folder)
            if value is not None:
                gi.Set(value)
            _set_colorspace(inp, gi)

        def connect(inp, usd_in):
            if inp.hasInterfaceName():
                usd_in.ConnectToSource(ng.ConnectableAPI(), _name(inp.getInterfaceName()),
                                       UsdShade.AttributeType.Input)
            elif inp.getNodeName():
                usd_in.ConnectToSource(Sdf.Path(f"{path}/{_name(inp.getNodeName())}.outputs:"
                                                f"{_name(inp.getOutputString() or 'out')}"))

        for node in graph.getNodes():
            self._shader(node, f"{path}/{_name(node.getName())}", connect)
        for out in graph.getOutputs():
            go = ng.CreateOutput(_name(out.getName()), _sdf_type(out.getType()))
            if out.getNodeName():
                go.ConnectToSource(Sdf.Path(f"{path}/{_name(out.getNodeName())}.outputs:"
                                            f"{_name(out.getOutputString() or 'out')}"))

    def _material(self, mat) -> None:
        from pxr import Sdf, UsdShade

        mpath = f"{ROOT}/Materials/{_name(mat.getName())}"
        material = UsdShade.Material.Define(self.stage, mpath)
        made: set[str] = set()

        def connect(inp, usd_in):
            graph = inp.getNodeGraphString()
            if graph:
                local = f"{mpath}/{_name(graph)}"
                if local not in made:  # the document's graph, referenced under the material
                    made.add(local)
                    ng = self.stage.DefinePrim(local, "NodeGraph")
                    ng.GetReferences().AddInternalReference(f"{ROOT}/NodeGraphs/{_name(graph)}")
                usd_in.ConnectToSource(Sdf.Path(f"{local}.outputs:{_name(inp.getOutputString() or 'out')}"))
            elif inp.getNodeName():
                node = self.doc.getNode(inp.getNodeName())
                if node is not None:
                    add_node(node)
                    usd_in.ConnectToSource(Sdf.Path(f"{mpath}/{_name(node.getName())}.outputs:"
                                                    f"{_name(inp.getOutputString() or 'out')}"))

        def add_node(node):
            p = f"{mpath}/{_name(node.getName())}"
            if p not in made:
                made.add(p)
                self._shader(node, p, connect)

        for inp in mat.getInputs():
            output = MATERIAL_OUTPUTS.get(inp.getType())
            node = inp.getConnectedNode()
            if output is None or node is None:
                continue
            add_node(node)
            material.CreateOutput(output, Sdf.ValueTypeNames.Token).ConnectToSource(
                Sdf.Path(f"{mpath}/{_name(node.getName())}.outputs:out"))


def document_layer(path: str):
    """An anonymous Sdf layer holding the UsdShade equivalent of the .mtlx at ``path``."""
    from pxr import Sdf

    path = os.path.abspath(path)
    doc, graphs = read_document(path)
    layer = Sdf.Layer.CreateAnonymous(os.path.basename(path) + ".usda")
    _Builder(doc, graphs, path, layer).build()
    _ORIGINS[layer.identifier] = path
    _INCLUDES[path] = _includes_of(doc, path)
    return layer


# ---------------------------------------------------------------------------
# composing a stage with the built layers in the documents' place


def _resolved(layer, asset_path: str) -> str:
    from pxr import Ar, Sdf

    ident = Sdf.ComputeAssetPathRelativeToLayer(layer, asset_path)
    resolved = str(Ar.GetResolver().Resolve(ident))
    return resolved


class _Redirector:
    """Finds the layers that lead to a .mtlx and makes their stand-ins."""

    def __init__(self, already: set[str]) -> None:
        self.already = already           # layers open before this stage: reloaded before they are copied
        self.done: dict[str, Any] = {}   # layer identifier -> stand-in layer, or None when unchanged
        self.docs: dict[str, Any] = {}   # .mtlx real path -> built layer
        self.visiting: set[str] = set()

    def mtlx(self, path: str):
        if path not in self.docs:
            self.docs[path] = document_layer(path)
        return self.docs[path]

    def open(self, path: str):
        """The layer at ``path`` as it is on disk now, or None (composition reports what is wrong)."""
        from pxr import Sdf, Tf

        try:
            layer = Sdf.Layer.FindOrOpen(path)
        except Tf.ErrorException:
            return None
        if layer is not None and layer.identifier in self.already and not layer.dirty and not layer.anonymous:
            layer.Reload()
        return layer

    def layer(self, layer):
        """The stand-in of ``layer`` (an anonymous copy) when anything below it names a .mtlx, else None."""
        key = layer.identifier
        if key in self.done:
            return self.done[key]
        if key in self.visiting:  # a cycle: USD reports it; leave it alone
            return None
        self.visiting.add(key)
        swap: dict[str, str] = {}
        for asset in layer.GetCompositionAssetDependencies():
            asset = str(asset)
            if not asset:
                continue
            resolved = _resolved(layer, asset)
            if is_mtlx(asset):
                if not resolved or not os.path.isfile(resolved):
                    continue  # missing: composition reports it, naming the asset
                swap[asset] = self.mtlx(resolved).identifier
                continue
            if not resolved:
                continue
            child = self.open(resolved)
            if child is None:
                continue
            stand_in = self.layer(child)
            if stand_in is not None:
                swap[asset] = stand_in.identifier
        self.visiting.discard(key)
        self.done[key] = _copy_with(layer, swap) if swap else None
        return self.done[key]


def _copy_with(layer, swap: dict[str, str]):
    """An anonymous copy of ``layer`` with the asset paths in ``swap`` replaced
    and every other relative asset path anchored to ``layer``'s location."""
    from pxr import Sdf, UsdUtils

    copy = Sdf.Layer.CreateAnonymous(os.path.basename(layer.realPath or layer.identifier))
    copy.TransferContent(layer)

    def modify(asset: str) -> str:
        if asset in swap:
            return swap[asset]
        if not asset or "://" in asset or asset.startswith("anon:"):
            return asset
        anchored = Sdf.ComputeAssetPathRelativeToLayer(layer, asset)
        return anchored or asset

    UsdUtils.ModifyAssetPaths(copy, modify)
    _ORIGINS[copy.identifier] = layer.realPath or layer.identifier
    return copy


def redirected_root(path: str, already: set[str] | None = None):
    """The root layer to open for the stage at ``path``: None when no layer of
    it names a .mtlx (open it as it is), else the anonymous stand-in of its
    root layer. ``already``: identifiers of layers open before (reloaded
    before they are read). Raises StageError naming a .mtlx that MaterialX
    cannot read."""
    _release_unused()
    if is_mtlx(path):  # a MaterialX document opened as the stage itself
        layer = document_layer(path)
        with _LOCK:
            _HELD[layer.identifier] = []
        return layer
    redirect = _Redirector(already or set())
    root = redirect.open(path)
    if root is None:
        return None
    stand_in = redirect.layer(root)
    if stand_in is not None:
        with _LOCK:
            _HELD[stand_in.identifier] = [lay for lay in redirect.done.values() if lay is not None] \
                + list(redirect.docs.values())
    return stand_in


def _release_unused() -> None:
    """Let go of the stand-ins of stages that are gone (their root stand-in no longer exists)."""
    from pxr import Sdf

    with _LOCK:
        for ident in [i for i in list(_HELD) if Sdf.Layer.Find(i) is None]:
            _HELD.pop(ident, None)
        for ident in [i for i in list(_ORIGINS) if Sdf.Layer.Find(i) is None]:
            _ORIGINS.pop(ident, None)
