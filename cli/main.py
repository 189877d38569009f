"""The ``pointsss`` command: one module per subcommand, each with ``register``.

A subcommand module defines ``register(subparsers) -> argparse.ArgumentParser``
and sets ``func`` (taking the parsed args, returning an exit code) as the
parser default. A bad option prints one line and exits 2 (numbers are checked by
the table of ``pointsss.limits``). Errors raised on purpose (``PointsssError``)
print one line and exit with their code; anything else prints one line too,
with the traceback only under ``--debug``.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
import traceback
from typing import NoReturn, Sequence

# subcommand name -> module under pointsss.cli
COMMANDS = {
    "render": "render",
    "bake": "bake",
    "evaluate": "evaluate",
    "assemble": "assemble",
    "submit": "submit",
    "serve": "serve",
    "report": "report",
    "study": "study",
    "inspect": "inspect_cloud",
    "export-points": "export_points",
}

EXIT_INTERNAL = 70
EXIT_USAGE = 2


class Parser(argparse.ArgumentParser):
    """argparse with a one-line error: ``pointsss render: error: argument --spp: ...`` and exit 2
    (the usage is one ``--help`` away, not printed above every mistake)."""

    def error(self, message: str) -> "NoReturn":  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}; see {self.prog} --help\n")


def build_parser() -> argparse.ArgumentParser:
    from pointsss import __version__

    parser = Parser(
        prog="pointsss",
        description="Bake irradiance point clouds from USD shots and evaluate disk-corrected subsurface scattering per tile.",
    )
    parser.add_argument("--version", action="version", version=f"pointsss {__version__}")
    parser.add_argument("--debug", action="store_true", help="print tracebacks of unexpected errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module in COMMANDS.items():
        full = f"pointsss.cli.{module}"
        if importlib.util.find_spec(full) is None:
            continue
        importlib.import_module(full).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from pointsss.errors import PointsssError

    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as stop:  # a usage error (its line is printed) or --help / --version: the code, returned
        code = 0 if stop.code is None else stop.code
        return code if isinstance(code, int) else EXIT_USAGE
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        code = args.func(args)
        return int(code or 0)
    except PointsssError as err:
        print(f"pointsss {args.command}: error: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print(f"pointsss {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # noqa: BLE001 - the last line of defence: one line, not a traceback
        if args.debug:
            traceback.print_exc()
        print(f"pointsss {args.command}: internal error: {type(err).__name__}: {err} (re-run with --debug for the traceback)",
              file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
