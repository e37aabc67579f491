"""The ``lapsim`` command, built from :data:`lapsim.commands.COMMANDS`. Each subcommand has ``--help``;
user errors print one line and exit 2."""

from __future__ import annotations

import argparse
import sys

from lapsim import __version__
from lapsim.commands import COMMANDS
from lapsim.errors import LapsimError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lapsim",
        description="lapsim: a MuJoCo simulator of robotic laparoscopic training and a learning-from-demonstration "
                    "toolkit.")
    parser.add_argument("--version", action="version", version=f"lapsim {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for command in COMMANDS:
        p = sub.add_parser(command.name, help=command.help, description=command.description)
        add, run = command.functions()
        add(p)
        if run is not None:
            p.set_defaults(func=run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except LapsimError as exc:
        print(f"lapsim {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"lapsim {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader of our output went away (`lapsim ... | head`): stop quietly
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
