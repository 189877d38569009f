"""The generated gRPC modules of pointsss.rpc.v1.

They are generated at build time from proto/ and installed with the package.
In a source checkout whose build predates a change to proto/, they are
generated on first use into a cache folder (grpcio-tools is a build
dependency), so that the services work without a rebuild.
"""

from __future__ import annotations

import hashlib
import importlib
import os
import sys
from pathlib import Path
from types import ModuleType

_STEMS = ("common", "bake", "evaluate")


def _proto_dir() -> Path | None:
    here = Path(__file__).resolve().parent
    candidate = here.parent / "proto"
    return candidate if (candidate / "pointsss" / "rpc" / "v1").is_dir() else None


def _generate_into_cache() -> None:
    proto_root = _proto_dir()
    if proto_root is None:
        raise ImportError("pointsss.rpc.v1 generated code is missing and proto/ is not available: reinstall pointsss")
    protos = sorted((proto_root / "pointsss" / "rpc" / "v1").glob("*.proto"))
    digest = hashlib.sha256(b"".join(p.read_bytes() for p in protos)).hexdigest()[:16]
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "pointsss" / f"rpc-{digest}"
    target = cache / "pointsss" / "rpc" / "v1"
    if not all((target / f"{s}_pb2.py").exists() and (target / f"{s}_pb2_grpc.py").exists() for s in _STEMS):
        from grpc_tools import protoc  # build dependency of pointsss
        import tempfile

        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".rpc-", dir=cache.parent))
        args = ["protoc", f"-I{proto_root}", f"--python_out={tmp}", f"--grpc_python_out={tmp}"] + [str(p) for p in protos]
        if protoc.main(args) != 0:
            raise ImportError(f"cannot generate gRPC code from {proto_root}")
        try:
            os.replace(tmp, cache)
        except OSError:  # another process won the race: use its copy
            import shutil

            shutil.rmtree(tmp, ignore_errors=True)
    import pointsss.rpc.v1 as pkg

    if str(target) not in pkg.__path__:
        pkg.__path__.append(str(target))


def _load(name: str) -> ModuleType:
    try:
        return importlib.import_module(f"pointsss.rpc.v1.{name}")
    except ImportError:
        _generate_into_cache()
        return importlib.import_module(f"pointsss.rpc.v1.{name}")


common_pb2 = _load("common_pb2")
bake_pb2 = _load("bake_pb2")
bake_pb2_grpc = _load("bake_pb2_grpc")
evaluate_pb2 = _load("evaluate_pb2")
evaluate_pb2_grpc = _load("evaluate_pb2_grpc")

__all__ = ["common_pb2", "bake_pb2", "bake_pb2_grpc", "evaluate_pb2", "evaluate_pb2_grpc"]
del sys
