"""The generated gRPC modules of pointsss.rpc.v1.

They are generated at build time from proto/ and installed with the package.
In a source checkout whose build predates a change to proto/ (a .proto newer
than the built code), they are generated on first use into a cache folder
(grpcio-tools is a build dependency) and loaded from there, so that the
services follow proto/ without a rebuild.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import os
import sys
from pathlib import Path
from types import ModuleType

_STEMS = ("common", "bake", "evaluate")


def _proto_dir() -> Path | None:
    here = Path(__file__).resolve().parent
    candidate = here.parent / "proto"
    return candidate if (candidate / "pointsss" / "rpc" / "v1").is_dir() else None


def _cache_dir(proto_root: Path) -> Path:
    protos = sorted((proto_root / "pointsss" / "rpc" / "v1").glob("*.proto"))
    digest = hashlib.sha256(b"".join(p.read_bytes() for p in protos)).hexdigest()[:16]
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "pointsss" / f"rpc-{digest}"
    target = cache / "pointsss" / "rpc" / "v1"
    if not all((target / f"{s}_pb2.py").exists() and (target / f"{s}_pb2_grpc.py").exists() for s in _STEMS):
        import shutil
        import tempfile

        from grpc_tools import protoc  # build dependency of pointsss

        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".rpc-", dir=cache.parent))
        args = ["protoc", f"-I{proto_root}", f"--python_out={tmp}", f"--grpc_python_out={tmp}"] + [str(p) for p in protos]
        if protoc.main(args) != 0:
            shutil.rmtree(tmp, ignore_errors=True)
            raise ImportError(f"cannot generate gRPC code from {proto_root}")
        try:
            os.replace(tmp, cache)
        except OSError:  # another process won the race: use its copy
            shutil.rmtree(tmp, ignore_errors=True)
    return target


def _installed_is_stale(proto_root: Path | None) -> bool:
    """In a source checkout: is the built code older than a .proto beside it?"""
    if proto_root is None:
        return False
    try:
        names = [f"{s}_pb2" for s in _STEMS] + [f"{s}_pb2_grpc" for s in _STEMS]
        specs = [importlib.util.find_spec(f"pointsss.rpc.v1.{n}") for n in names]
        if any(spec is None or not spec.origin for spec in specs):
            return True
        built = min(Path(spec.origin).stat().st_mtime for spec in specs)  # type: ignore[union-attr]
        return any(p.stat().st_mtime > built for p in (proto_root / "pointsss" / "rpc" / "v1").glob("*.proto"))
    except (ImportError, OSError):  # missing, or being reinstalled right now
        return True


def _load_all() -> dict[str, ModuleType]:
    proto_root = _proto_dir()
    names = [f"{s}_pb2" for s in _STEMS] + [f"{s}_pb2_grpc" for s in _STEMS]
    if not _installed_is_stale(proto_root):
        try:
            return {n: importlib.import_module(f"pointsss.rpc.v1.{n}") for n in names}
        except (ImportError, OSError):
            if proto_root is None:
                raise ImportError("pointsss.rpc.v1 generated code is missing: reinstall pointsss") from None
    assert proto_root is not None
    target = _cache_dir(proto_root)
    modules: dict[str, ModuleType] = {}
    for n in names:  # dependencies first: common before bake and evaluate
        full = f"pointsss.rpc.v1.{n}"
        spec = importlib.util.spec_from_file_location(full, target / f"{n}.py")
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[full] = module
        spec.loader.exec_module(module)
        modules[n] = module
    return modules


_modules = _load_all()
common_pb2 = _modules["common_pb2"]
bake_pb2 = _modules["bake_pb2"]
bake_pb2_grpc = _modules["bake_pb2_grpc"]
evaluate_pb2 = _modules["evaluate_pb2"]
evaluate_pb2_grpc = _modules["evaluate_pb2_grpc"]

__all__ = ["common_pb2", "bake_pb2", "bake_pb2_grpc", "evaluate_pb2", "evaluate_pb2_grpc"]
