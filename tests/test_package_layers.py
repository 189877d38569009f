"""Data flows one way through the package (docs/architecture.md, "Layers").

Every module of pointsss (python/pointsss, and services/ and cli/, installed
as pointsss.services and pointsss.cli) is read with ast, and each import in
it, at module level or inside a function (the lazy imports), in a
TYPE_CHECKING block, through importlib.import_module or through a package's
lazy-name table, is checked:

- a module may import its own layer and the layers below it, never one above;
- in a layer marked independent, one part never imports another (the bake and
  the evaluation know nothing of each other; the render above joins them);
- no module imports a private name (``_x``) from another module: what two
  modules share is public. Private submodules (``pointsss._core``,
  ``pointsss._lazy``) are modules, not names, and may be imported.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import pytest

REPO = Path(__file__).resolve().parents[1]

#: where each installed package's files are (pyproject.toml, [tool.scikit-build.wheel.packages])
PACKAGE_DIRS = {
    "pointsss": REPO / "python" / "pointsss",
    "pointsss.services": REPO / "services",
    "pointsss.cli": REPO / "cli",
}

#: modules built from C++ (no .py file to read)
EXTENSION_MODULES = {"pointsss._core"}


@dataclass(frozen=True)
class Layer:
    name: str
    parts: tuple[str, ...]  # module names; a part covers its submodules
    independent: bool = False  # its parts must not import each other


#: lowest first. A module belongs to the part with the longest matching name.
LAYERS: tuple[Layer, ...] = (
    # the compiled core (pointsss._core) imports nothing of the package: it is at the bottom
    Layer("foundation", ("pointsss._core", "pointsss._lazy", "pointsss.errors", "pointsss.atomic", "pointsss.outputs", "pointsss.limits",
                         "pointsss.naming", "pointsss.schema", "pointsss.log", "pointsss.resources", "pointsss.rpc", "pointsss.process_memory",
                         "pointsss.schemas")),
    # Stats.1 records are data: the bake and the evaluation write them, and they know neither;
    # formats and images are the building blocks of every table and page
    Layer("records", ("pointsss.stats", "pointsss.stats.record", "pointsss.stats.formats", "pointsss.stats.images")),
    Layer("model", ("pointsss.profiles", "pointsss.profile_table", "pointsss.random_walk", "pointsss.mc_table", "pointsss.hfunction", "pointsss.integrator", "pointsss.cloud", "pointsss.scene",
                    "pointsss.lighting", "pointsss.usd_out", "pointsss.validate", "pointsss.resume")),
    Layer("steps", ("pointsss.bake", "pointsss.evaluate"), independent=True),
    Layer("shot", ("pointsss.shot",)),
    # the entry points: report, farm tasks and job writers, CLI, services, and the package's own
    # public names (pointsss/__init__.py, which offers names of every layer)
    Layer("entry", ("pointsss.stats.report", "pointsss.stats.report_format", "pointsss.farm", "pointsss.cli",
                    "pointsss.services", "pointsss")),
)

#: parts that cover their own module only: a new module beside them needs its own place in LAYERS
EXACT_PARTS = {"pointsss", "pointsss.stats"}

#: names of the package root that any layer may import (they load nothing of the layers)
ROOT_NAMES = {"__version__"}


@dataclass(frozen=True)
class Import:
    line: int
    target: str  # the module imported (for ``from X import m`` with m a module: X.m)
    name: str | None  # the name taken from ``target``, if any
    how: str  # "import", "from", "importlib" or "lazy table"


def place(module: str) -> tuple[int, str] | None:
    """(layer index, part) of ``module``; None when no part covers it."""
    best: tuple[int, str] | None = None
    for i, layer in enumerate(LAYERS):
        for part in layer.parts:
            covers = module == part or (part not in EXACT_PARTS and module.startswith(part + "."))
            if covers and (best is None or len(part) > len(best[1])):
                best = (i, part)
    return best


def modules() -> dict[str, Path]:
    """Every module of the package: dotted name -> file."""
    out: dict[str, Path] = {}
    for package, base in PACKAGE_DIRS.items():
        for path in sorted(base.rglob("*.py")):
            rel = path.relative_to(base).with_suffix("").parts
            if any(p.startswith(".") or p == "__pycache__" for p in rel):
                continue
            parts = rel[:-1] if rel[-1] == "__init__" else rel
            out[".".join((package, *parts))] = path
    return out


def is_module(name: str, known: set[str]) -> bool:
    return name in known or name in EXTENSION_MODULES


def resolve(module: str, is_package: bool, level: int, name: str | None) -> str:
    """The absolute module of a relative import ``from .name`` written in ``module``."""
    if not level:
        return name or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join(base + ([name] if name else []))


def _lazy_table(tree: ast.Module) -> Iterator[tuple[int, str]]:
    """The modules named by a lazy-name table ``_LAZY = {...}`` (pointsss._lazy, PEP 562)."""
    for node in tree.body:
        targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(node, ast.AnnAssign) else []
        if not any(isinstance(t, ast.Name) and t.id == "_LAZY" for t in targets):
            continue
        if not isinstance(node.value, ast.Dict):
            continue
        for value in node.value.values:
            if isinstance(value, ast.Constant) and isinstance(value.value, str):
                yield value.lineno, value.value  # a submodule of this package
            elif isinstance(value, ast.Tuple) and value.elts and isinstance(value.elts[0], ast.Constant):
                yield value.lineno, "=" + str(value.elts[0].value)  # an absolute module name


def imports(module: str, source: str, *, is_package: bool, known: set[str]) -> list[Import]:
    """Every import of pointsss in ``source`` (the text of ``module``), wherever it is written."""
    tree = ast.parse(source)
    found: list[Import] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                found.append(Import(node.lineno, alias.name, None, "import"))
        elif isinstance(node, ast.ImportFrom):
            base = resolve(module, is_package, node.level, node.module)
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                if alias.name != "*" and is_module(sub, known):
                    found.append(Import(node.lineno, sub, None, "from"))
                else:
                    found.append(Import(node.lineno, base, alias.name, "from"))
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            found.append(Import(node.lineno, node.args[0].value, None, "importlib"))
    if is_package:
        for line, name in _lazy_table(tree):
            target = name[1:] if name.startswith("=") else f"{module}.{name}"
            found.append(Import(line, target, None, "lazy table"))
    return [i for i in found if i.target == "pointsss" or i.target.startswith("pointsss.")]


def problems(module: str, source: str, *, is_package: bool, known: set[str]) -> list[str]:
    """What is wrong with the imports of ``module``: one line each, naming the line and the rule."""
    here = place(module)
    if here is None:
        return [f"{module}: no layer covers this module: add it to LAYERS in tests/test_package_layers.py "
                "and docs/architecture.md"]
    out = []
    for imp in imports(module, source, is_package=is_package, known=known):
        where = f"{module}:{imp.line}"
        taken = f"{imp.target}.{imp.name}" if imp.name else imp.target
        if imp.name and imp.name.startswith("_") and not imp.name.startswith("__") and imp.target != module:
            out.append(f"{where}: imports the private name {imp.name} from {imp.target}: make it public there, "
                       "or keep it in one module")
        if imp.target == "pointsss" and imp.name in ROOT_NAMES:
            continue
        there = place(imp.target)
        if there is None or imp.target == module:
            continue
        if there[0] > here[0]:
            out.append(f"{where}: {LAYERS[here[0]].name} layer ({here[1]}) imports {taken} of the higher "
                       f"{LAYERS[there[0]].name} layer ({imp.how})")
        elif there[0] == here[0] and LAYERS[here[0]].independent and there[1] != here[1]:
            out.append(f"{where}: {here[1]} imports {taken}: in the {LAYERS[here[0]].name} layer "
                       f"{' and '.join(LAYERS[here[0]].parts)} do not import each other ({imp.how})")
    return out


# --------------------------------------------------------------------------- the package itself


def test_the_walk_sees_the_whole_package():
    mods = modules()
    for name in ("pointsss", "pointsss.errors", "pointsss.stats.record", "pointsss.bake.bake", "pointsss.evaluate.tile",
                 "pointsss.shot.render", "pointsss.shot.study", "pointsss.stats.report", "pointsss.cli.main",
                 "pointsss.services.server"):
        assert name in mods, name
    # lazy imports inside functions are seen: the study bakes and evaluates from inside its runner
    study = imports("pointsss.shot.study", mods["pointsss.shot.study"].read_text(), is_package=False, known=set(mods))
    targets = {i.target for i in study}
    assert any(t.startswith("pointsss.bake") for t in targets) and any(t.startswith("pointsss.evaluate") for t in targets)


def test_every_module_imports_only_its_layer_and_below_and_no_private_names():
    mods = modules()
    known = set(mods)
    found = []
    for name, path in mods.items():
        found += problems(name, path.read_text(), is_package=path.name == "__init__.py", known=known)
    assert not found, "imports against the layers (docs/architecture.md):\n" + "\n".join(found)


# --------------------------------------------------------------------------- the checker, on made-up modules

KNOWN = {"pointsss", "pointsss.bake", "pointsss.bake.bake", "pointsss.evaluate", "pointsss.evaluate.tile",
         "pointsss.shot", "pointsss.shot.render", "pointsss.stats", "pointsss.stats.record", "pointsss.stats.report",
         "pointsss.errors", "pointsss._lazy", "pointsss._core"}


@pytest.mark.parametrize("module, source, expected", [
    # a lazy import of a higher layer inside a function
    ("pointsss.evaluate.tile", "def f():\n    from ..shot.render import render\n", "steps layer (pointsss.evaluate) imports "
     "pointsss.shot.render.render of the higher shot layer"),
    # the records importing what writes them
    ("pointsss.stats.record", "import pointsss.bake.bake\n", "records layer (pointsss.stats.record) imports pointsss.bake.bake"),
    # a package's lazy-name table naming a higher module
    ("pointsss.stats", "_LAZY = {'build_report': 'report'}\n", "imports pointsss.stats.report of the higher entry layer (lazy table)"),
    ("pointsss.bake.bake", "import importlib\nm = importlib.import_module('pointsss.stats.report')\n", "(importlib)"),
    # two parts of an independent layer
    ("pointsss.evaluate.tile", "from ..bake import bake\n", "pointsss.bake and pointsss.evaluate do not import each other"),
    # a private name of another module
    ("pointsss.shot.render", "from ..stats.report import _CSS\n", "imports the private name _CSS from pointsss.stats.report"),
    # a module no layer covers
    ("pointsss.newthing", "", "no layer covers this module"),
])
def test_the_checker_finds(module, source, expected):
    found = problems(module, source, is_package=module in ("pointsss", "pointsss.stats"), known=KNOWN)
    assert any(expected in p for p in found), found


@pytest.mark.parametrize("module, source", [
    ("pointsss.shot.render", "from ..bake.bake import bake\nfrom ..evaluate.tile import evaluate_tile\n"),
    ("pointsss.bake.bake", "from ..stats.record import StatsRecorder\nfrom .. import __version__\n"),
    ("pointsss.stats.report", "def f():\n    from ..shot.render import render\n"),
    ("pointsss.cloud.pointcloud", "from pointsss import _core\nfrom .._lazy import lazy_names\n"),
    ("pointsss.scene.stage", "from .geometry import triangulate\nfrom ..cloud import store\n"),
])
def test_the_checker_allows(module, source):
    assert problems(module, source, is_package=False, known=KNOWN) == []
