"""The ``nacnet`` command line.

Each subcommand lives in its own module under :mod:`nacnet.commands`; that module defines

- ``HELP``: a one-line description,
- ``add_arguments(parser: argparse.ArgumentParser) -> None``,
- ``run(args: argparse.Namespace) -> int``: the exit code.

Modules are imported lazily, so ``nacnet --help`` stays fast and a subcommand's heavy imports
(OpenCV, h5py, TensorBoard) are only paid by that subcommand. User errors (``ValueError``,
``FileNotFoundError``, ...) are printed as one readable line on stderr with exit code 2; a
traceback is shown only with ``--debug``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# (name, module) of every subcommand, in the order shown by ``nacnet --help``.
SUBCOMMANDS: tuple[tuple[str, str], ...] = (
    ("demo", "nacnet.commands.demo"),
    ("estimate", "nacnet.commands.estimate"),
    ("benchmark", "nacnet.commands.benchmark"),
    ("train", "nacnet.commands.train"),
    ("prepare", "nacnet.commands.prepare"),
    ("export", "nacnet.commands.export"),
    ("convert", "nacnet.commands.convert"),
)

USER_ERRORS = (ValueError, FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError, KeyError, OSError)


def _load(module: str):
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:  # subcommand not part of this build
        if exc.name == module:
            return None
        raise


def build_parser(selected: str | None = None) -> tuple[argparse.ArgumentParser, dict]:
    """The parser; only ``selected``'s arguments are built (all of them if None), so that
    ``nacnet --help`` and each subcommand pay only for their own imports."""
    from nacnet import __version__

    parser = argparse.ArgumentParser(
        prog="nacnet",
        description="NACNet: robust two-view geometry (essential matrix and relative pose) "
        "with a noise-aware Deep Sets consensus network.",
    )
    parser.add_argument("--version", action="version", version=f"nacnet {__version__}")
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    modules = {}
    for name, module_name in SUBCOMMANDS:
        module = _load(module_name)
        if module is None:
            continue
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        if selected is None or selected == name:
            module.add_arguments(p)
        modules[name] = module
    return parser, modules


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    names = {name for name, _ in SUBCOMMANDS}
    selected = next((a for a in argv if a in names), "")  # "": no subcommand, build none
    parser, modules = build_parser(selected)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return int(modules[args.command].run(args) or 0)
    except KeyboardInterrupt:
        print(f"nacnet {args.command}: interrupted", file=sys.stderr)
        return 130
    except USER_ERRORS as exc:
        if args.debug:
            raise
        msg = str(exc) if not isinstance(exc, KeyError) else f"missing key {exc}"
        # one line, whatever the message (a YAML parser's error spans several)
        msg = " ".join(part.strip() for part in msg.splitlines() if part.strip()) or type(exc).__name__
        print(f"nacnet {args.command}: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
