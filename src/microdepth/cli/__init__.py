"""The ``microdepth`` command line: parses arguments and calls the library.

Each sub-command lives in its own ``_<name>.py`` module exposing
``add_parser(subparsers)``; the parser it adds sets ``func`` to a function
taking the parsed namespace and returning an exit status. Errors raised on
purpose by the library (``MicrodepthError``) are printed as one line, and
commands that go on past bad files list them with `print_failures`; either
way each file is named once.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Iterable, Sequence

from microdepth import __version__
from microdepth._errors import MicrodepthError, with_source

#: Sub-command modules, in the order ``microdepth --help`` lists them.
COMMANDS = (
    "_demo",
    "_features",
    "_grid",
    "_models",
    "_train",
    "_calibrate",
    "_pretrain",
    "_evaluate",
    "_predict",
    "_reference",
    "_watch",
    "_lock",
    "_simulate",
    "_limit",
    "_reproduce",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="microdepth",
        description="Depth of transparent optical microrobots from brightfield frames.",
    )
    parser.add_argument("--version", action="version", version=f"microdepth {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        importlib.import_module(f"microdepth.cli.{name}").add_parser(sub)
    return parser


def print_failures(what: str, failures: Iterable[tuple[object, str]]) -> None:
    """Print ``<n> <what>:`` and one line per (file, problem) to stderr.

    The problem may be an error's whole text, which already names the file
    (``"a.png: file is empty"``); the file is then not named again.
    """
    lines = [f"  {with_source(name, problem)}" for name, problem in failures]
    print(f"{len(lines)} {what}:", *lines, sep="\n", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        status: int = args.func(args)
    except MicrodepthError as exc:
        print(f"microdepth {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"microdepth {args.command}: interrupted", file=sys.stderr)
        return 130
    return status


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
