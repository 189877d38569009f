"""The ``pointsss`` command: one module per subcommand, each with ``register``.

A subcommand module defines ``register(subparsers) -> argparse.ArgumentParser``
and sets ``func`` (taking the parsed args, returning an exit code) as the
parser default. A bad option prints one line and exits 2 (numbers are checked by
the table of ``pointsss.limits``). Errors raised on purpose (``PointsssError``)
print one line and exit with their code; anything else prints one line too,
with the traceback only under ``--debug``. SIGINT (Ctrl-C) and SIGTERM stop a
command the same way, with one line and exit 130 or 143 (``EXIT_CODES``).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import signal
import sys
import threading
import traceback
from typing import Iterator, NoReturn, Sequence

# subcommand name -> (module under pointsss.cli, its one-line help as the module registers it). Only the
# subcommand a command line names is imported and registered, so that `pointsss --help` and every task
# start without the other subcommands' imports; tests/test_bench_shot.py checks that these lines match.
COMMANDS = {
    "render": ("render", "render a shot's SSS on this machine: bake, every tile and assembly per frame"),
    "bake": ("bake", "bake the irradiance point cloud of one frame"),
    "evaluate": ("evaluate", "render the SSS of one frame tile from a baked cloud into an EXR"),
    "assemble": ("assemble", "stitch tile EXRs into the frame EXR"),
    "submit": ("submit", "write a farm job for a shot (Open Job Description or OpenCue), and optionally submit it"),
    "serve": ("serve", "run the bake service or an evaluation worker as a gRPC server"),
    "report": ("report", "per-shot table of samples, memory, disk and time (table, json, csv, md or html)"),
    "study": ("study", "speed against error: sweep cloud density, disk on/off, disk_scale and max_solid_angle "
                       "against a dense reference"),
    "inspect": ("inspect_cloud", "print a cloud store's manifest, groups, bounds, bytes per attribute and integrity"),
    "export-points": ("export_points", "write a UsdGeomPoints preview of a cloud (for usdview)"),
}

#: The commands that run once and exit (pointsss.process_memory: they keep freed memory for reuse).
ONE_SHOT_COMMANDS = frozenset({"render", "bake", "evaluate", "assemble", "study", "export-points"})

EXIT_INTERNAL = 70
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT
EXIT_TERMINATED = 143  # 128 + SIGTERM

#: Every exit code of the pointsss command, for `pointsss --help` and docs/farm.md.
EXIT_CODES: tuple[tuple[int, str], ...] = (
    (0, "done (a --resume run that had nothing left to do included)"),
    (1, "a pointsss error of no other kind"),
    (2, "bad input or usage: an argument, setting or file content is wrong"),
    (3, "the stage cannot be used (cannot be opened, no SSS material)"),
    (4, "not found: a stage, cloud, tile or prim that was asked for is missing"),
    (5, "a cloud is damaged (checksum) or stale (baked from another stage or frame)"),
    (6, "an output cannot be written (permissions, full disk, bad path)"),
    (7, "permission denied or not authenticated: a path outside a service's roots, a wrong or missing token"),
    (8, "a service is unavailable or failed (--bake-service, --workers)"),
    (9, "out of memory: the shot's ray scene does not fit this machine (run it on a node with more)"),
    (EXIT_INTERNAL, "internal error, a bug: re-run with --debug and report the traceback"),
    (EXIT_INTERRUPTED, "interrupted by SIGINT (Ctrl-C)"),
    (EXIT_TERMINATED, "terminated by SIGTERM"),
)


def exit_codes_text() -> str:
    return "exit codes:\n" + "\n".join(f"  {code:>3}  {meaning}" for code, meaning in EXIT_CODES)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that a command stops as on Ctrl-C
    (a render cancels its tasks and kills its workers) and exits 143."""


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated()


@contextlib.contextmanager
def _sigterm_raises() -> Iterator[None]:
    """While a command runs, SIGTERM raises Terminated (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _stop_hint(args: argparse.Namespace) -> str:
    """What to do after a local render was stopped (renders through services cannot resume)."""
    local_render = args.command == "render" and not (getattr(args, "bake_service", None) or getattr(args, "workers", None))
    return "; what finished is kept: re-run with --resume to skip it" if local_render else ""


class Parser(argparse.ArgumentParser):
    """argparse with a one-line error: ``pointsss render: error: argument --spp: ...`` and exit 2
    (the usage is one ``--help`` away, not printed above every mistake)."""

    def error(self, message: str) -> "NoReturn":  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}; see {self.prog} --help\n")


class _VersionAction(argparse.Action):
    """--version, reading the installed version only when asked (importlib.metadata is not free)."""

    def __init__(self, option_strings: Sequence[str], dest: str = argparse.SUPPRESS, **kwargs: object) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS,
                         help="show the version and exit")

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: object,
                 option_string: str | None = None) -> None:
        from pointsss import __version__

        print(f"pointsss {__version__}")
        parser.exit()


#: the global options that take a value (``--log-level debug``): their value is not the subcommand
_VALUE_OPTIONS = ("--log-level", "--log-format")


def _named_command(argv: Sequence[str]) -> str | None:
    """The subcommand of a command line: its first argument that is neither an option nor an option's value."""
    skip = False
    for arg in argv:
        if skip:
            skip = False
            continue
        if arg == "--":
            return None
        if arg in _VALUE_OPTIONS:
            skip = True
            continue
        if not arg.startswith("-"):
            return arg
    return None


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The ``pointsss`` parser. With ``argv``, only the subcommand it names is imported and
    registered in full (the others are listed by name and help line); without, every one is."""
    parser = Parser(
        prog="pointsss",
        description="Bake irradiance point clouds from USD shots and evaluate disk-corrected subsurface scattering per tile.",
        epilog=exit_codes_text(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action=_VersionAction)
    parser.add_argument("--debug", action="store_true", help="print tracebacks of unexpected errors")
    from pointsss.log import add_options

    add_options(parser)  # -v, -q, --log-level, --log-format: before the subcommand
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    wanted = None if argv is None else _named_command(argv)
    for name, (module, summary) in COMMANDS.items():
        if argv is not None and name != wanted:
            sub.add_parser(name, help=summary, add_help=False)
            continue
        full = f"pointsss.cli.{module}"
        if importlib.util.find_spec(full) is None:
            continue
        importlib.import_module(full).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from pointsss.errors import PointsssError

    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    try:
        args = parser.parse_args(argv)
    except SystemExit as stop:  # a usage error (its line is printed) or --help / --version: the code, returned
        code = 0 if stop.code is None else stop.code
        return code if isinstance(code, int) else EXIT_USAGE
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    from pointsss.log import configure_from
    from pointsss.stats.record import book_process_startup

    # timestamped (or JSON) lines on stdout, progress among them when it is not a terminal; errors stay one
    # line on stderr
    configure_from(args, stream="stdout")
    book_process_startup()  # the tile or bake record this command writes shows its start-up as a phase
    if args.command in ONE_SHOT_COMMANDS:
        from pointsss.process_memory import keep_freed_memory

        keep_freed_memory()  # big arrays reuse freed heap instead of faulting in fresh pages
    try:
        with _sigterm_raises():
            code = args.func(args)
        return int(code or 0)
    except PointsssError as err:
        print(f"pointsss {args.command}: error: {err}", file=sys.stderr)
        return err.exit_code
    except Terminated:
        print(f"pointsss {args.command}: terminated by SIGTERM{_stop_hint(args)}", file=sys.stderr)
        return EXIT_TERMINATED
    except KeyboardInterrupt:
        print(f"pointsss {args.command}: interrupted by SIGINT{_stop_hint(args)}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as err:  # noqa: BLE001 - the last line of defence: one line, not a traceback
        if args.debug:
            traceback.print_exc()
        print(f"pointsss {args.command}: internal error: {type(err).__name__}: {err} (re-run with --debug for the traceback)",
              file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
