"""Mutation check: does the suite catch a wrong picture?

Applies each deliberate bug of MUTATIONS, one at a time, to the installed
pointsss package and runs the tests that should catch it. The installed files
are never modified: each bug is applied to a module's source as it is imported
(an import hook placed by a ``sitecustomize`` on PYTHONPATH), so it reaches
every process the tests start too (CLI subprocesses, render workers, gRPC
servers). A bug whose text is no longer in the source is reported as "not
applied", never as caught.

    .venv/bin/python tests/mutation_check.py            # every mutation
    .venv/bin/python tests/mutation_check.py --list
    .venv/bin/python tests/mutation_check.py swap-rg-irradiance --tests tests/test_coloured_light.py

Exit status: 0 when every applied mutation was caught, 1 otherwise. See
docs/reliability.md for the list and the last results.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import textwrap
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ENV_MUTATION = "POINTSSS_MUTATION"


@dataclass(frozen=True)
class Mutation:
    name: str
    module: str  # dotted module name inside the installed package
    find: str  # exact source text, present once
    replace: str
    tests: tuple[str, ...]  # pytest arguments: files or node ids
    what: str = ""


MUTATIONS: tuple[Mutation, ...] = (
    Mutation(
        "swap-rg-irradiance", "pointsss.bake.bake",
        "        cloud = PointCloud(positions, normals, areas, irradiance,",
        "        irradiance = irradiance[:, [1, 0, 2]].copy()\n"
        "        cloud = PointCloud(positions, normals, areas, irradiance,",
        ("tests/test_coloured_light.py", "tests/test_bake_pipeline.py", "tests/test_render_pipeline.py",
         "tests/test_examples_render.py", "tests/test_evaluate_edge.py", "tests/test_reliability_numerics.py"),
        "the R and G channels of the baked irradiance swapped"),
    Mutation(
        "fresnel-at-normal-incidence", "pointsss.evaluate.shading",
        "ft = fresnel_transmittance(np.asarray(eta, np.float64), np.asarray(cos_out, np.float64))",
        "ft = fresnel_transmittance(np.asarray(eta, np.float64), np.ones_like(np.asarray(cos_out, np.float64)))",
        ("tests/test_coloured_light.py", "tests/test_services_render.py", "tests/test_render_pipeline.py",
         "tests/test_examples_render.py"),
        "F_t(eta, 1) instead of F_t(eta, cos w_o) in the radiance"),
    Mutation(
        "no-fresnel", "pointsss.evaluate.shading",
        "return np.asarray(exitance, np.float64) * (ft * INV_PI)[:, None]",
        "return np.asarray(exitance, np.float64) * (np.ones_like(ft) * INV_PI)[:, None]",
        ("tests/test_examples_render.py",),
        "F_t dropped from the radiance"),
    Mutation(
        "overlap-off-by-one", "pointsss.evaluate.assemble",
        "return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]",
        "return a[0] < b[2] - 1 and b[0] < a[2] - 1 and a[1] < b[3] - 1 and b[1] < a[3] - 1",
        ("tests/test_assemble_boundaries.py", "tests/test_evaluate_exr_assemble.py"),
        "one-pixel overlaps accepted by the assembler"),
    Mutation(
        "delete-old-store-first", "pointsss.atomic",
        "    os.rename(final, old)\n",
        "    shutil.rmtree(final)\n    os.makedirs(old)\n",
        ("tests/test_outputs_rule.py", "tests/test_reliability_crash.py"),
        "atomic_directory deletes the old store before the new one is renamed in"),
    Mutation(
        "skip-inner-chunk-crc", "pointsss.cloud.store",
        "if crc32c.crc32c(buf[:-4]) != int.from_bytes(buf[-4:], \"little\"):",
        "if False:",
        ("tests/test_store_cloud.py", "tests/test_store_codecs.py", "tests/test_reliability_fuzz.py"),
        "the inner-chunk CRC check skipped on the direct read path"),
)

SITECUSTOMIZE = textwrap.dedent('''
    """Applies the mutation named in $POINTSSS_MUTATION to a module's source as it is imported."""
    import importlib.abc
    import importlib.machinery
    import json
    import os
    import sys

    _SPEC = json.loads(os.environ["POINTSSS_MUTATION"])


    class _MutatingLoader(importlib.machinery.SourceFileLoader):
        def get_code(self, fullname):
            source = self.get_data(self.path).decode("utf-8")
            if source.count(_SPEC["find"]) != 1:
                raise ImportError(f"mutation {_SPEC['name']}: its text is not once in {self.path}")
            with open(_SPEC["marker"], "a") as fh:
                fh.write(f"{os.getpid()}\\n")
            return compile(source.replace(_SPEC["find"], _SPEC["replace"]), self.path, "exec", dont_inherit=True)


    class _MutatingFinder(importlib.abc.MetaPathFinder):
        def find_spec(self, fullname, path=None, target=None):
            if fullname != _SPEC["module"]:
                return None
            for finder in sys.meta_path:
                if finder is self or not hasattr(finder, "find_spec"):
                    continue
                spec = finder.find_spec(fullname, path, target)
                if spec is not None:
                    if spec.origin and spec.origin.endswith(".py"):
                        spec.loader = _MutatingLoader(fullname, spec.origin)
                    return spec
            return None


    sys.meta_path.insert(0, _MutatingFinder())
''')

_FAILED = re.compile(r"^(?:FAILED|ERROR) (\S+)", re.MULTILINE)


@dataclass
class Outcome:
    mutation: Mutation
    applied: bool = False
    caught: bool = False
    failed_tests: list[str] = field(default_factory=list)
    seconds: float = 0.0
    returncode: int = 0


def run_one(m: Mutation, tests: tuple[str, ...], python: str, timeout_s: float) -> Outcome:
    out = Outcome(m)
    with tempfile.TemporaryDirectory(prefix="pointsss-mutation-") as tmp:
        hook = Path(tmp) / "hook"
        hook.mkdir()
        (hook / "sitecustomize.py").write_text(SITECUSTOMIZE)
        marker = Path(tmp) / "applied"
        env = dict(os.environ)
        env[ENV_MUTATION] = json.dumps({"name": m.name, "module": m.module, "find": m.find, "replace": m.replace,
                                        "marker": str(marker)})
        env["PYTHONPATH"] = os.pathsep.join([str(hook), *filter(None, [env.get("PYTHONPATH")])])
        env["PYTHONDONTWRITEBYTECODE"] = "1"
        start = time.monotonic()
        proc = subprocess.run([python, "-m", "pytest", "-q", "-rfE", "-p", "no:cacheprovider", *tests],
                              cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout_s)
        out.seconds = time.monotonic() - start
        out.returncode = proc.returncode
        out.applied = marker.is_file() and marker.stat().st_size > 0
        out.failed_tests = sorted(set(_FAILED.findall(proc.stdout)))
        out.caught = out.applied and proc.returncode == 1 and bool(out.failed_tests)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("names", nargs="*", help="mutations to run (default: all)")
    parser.add_argument("--list", action="store_true", help="list the mutations and exit")
    parser.add_argument("--tests", nargs="+", help="pytest arguments instead of each mutation's own tests")
    parser.add_argument("--python", default=sys.executable, help="the interpreter that has pointsss installed")
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds per mutation run")
    args = parser.parse_args(argv)
    by_name = {m.name: m for m in MUTATIONS}
    if args.list:
        for m in MUTATIONS:
            print(f"{m.name:32s} {m.module:28s} {m.what}")
        return 0
    unknown = [n for n in args.names if n not in by_name]
    if unknown:
        parser.error(f"unknown mutation(s) {', '.join(unknown)}: see --list")
    chosen = [by_name[n] for n in args.names] or list(MUTATIONS)
    results = []
    for m in chosen:
        r = run_one(m, tuple(args.tests or m.tests), args.python, args.timeout)
        results.append(r)
        verdict = "CAUGHT" if r.caught else ("NOT APPLIED" if not r.applied else "MISSED")
        print(f"{m.name:32s} {verdict:12s} {r.seconds:6.1f} s  exit {r.returncode}", flush=True)
        for t in r.failed_tests:
            print(f"    {t}")
    print("command:", " ".join([Path(sys.executable).name, "tests/mutation_check.py", *(argv or sys.argv[1:])]))
    return 0 if all(r.caught for r in results if r.applied) and all(r.applied for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
