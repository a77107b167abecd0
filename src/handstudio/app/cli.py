"""The `handstudio` command line.

    handstudio                 open the window
    handstudio FILE            open the window with FILE (a model file for now)
    handstudio COMMAND ...     run a subcommand (`handstudio --help` lists them)

Each subcommand is a module src/handstudio/app/commands/<name>.py with `add_parser(subparsers)` and
`run(args) -> int`, listed once in COMMANDS below. Command modules must be cheap to import:
headless commands never import Qt, VTK or pyvista (the window lives behind `gui`, which
imports them inside its run()). An engine.core.errors.HandStudioError raised by a command is
printed as one line on stderr and the exit status is 2.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from handstudio.engine.core.errors import HandStudioError

# The one list of subcommands: module paths, in the order `--help` shows them.
COMMANDS = [
    "handstudio.app.commands.gui",
    "handstudio.app.commands.info",
    "handstudio.app.commands.screenshot",
    "handstudio.app.commands.synth",
    "handstudio.app.commands.fit",
    "handstudio.app.commands.track",
    "handstudio.app.commands.train",
    "handstudio.app.commands.eval",
    "handstudio.app.commands.eval_joints",
    "handstudio.app.commands.export",
    "handstudio.app.commands.devices",
    "handstudio.app.commands.record",
]

PROG = "handstudio"


def _load_commands():
    return [importlib.import_module(name) for name in COMMANDS]


def build_parser(modules=None) -> argparse.ArgumentParser:
    """The argparse parser with every command of COMMANDS registered."""
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="HandStudio: a personalised hand model from depth images "
                    "(Khamis et al., CVPR 2015). With no command, opens the window; "
                    "with a FILE instead of a command, opens the window with that file.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", title="commands")
    for mod in modules if modules is not None else _load_commands():
        mod.add_parser(sub)
    return parser


def _command_names(parser: argparse.ArgumentParser) -> set:
    for action in parser._subparsers._group_actions:  # noqa: SLF001 (argparse has no API)
        if isinstance(action, argparse._SubParsersAction):
            return set(action.choices)
    return set()


def main(argv=None) -> int:
    """Entry point of the `handstudio` script; returns the process exit status."""
    from handstudio.engine.core.threads import limit_blas_threads

    limit_blas_threads()      # one BLAS thread here and in every process started from here
    argv = list(sys.argv[1:] if argv is None else argv)
    modules = _load_commands()
    parser = build_parser(modules)
    names = _command_names(parser)
    # `handstudio` alone opens the window; `handstudio FILE` (not a command) opens FILE.
    if not argv:
        argv = ["gui"]
    elif not argv[0].startswith("-") and argv[0] not in names:
        argv = ["gui"] + argv
    args = parser.parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except HandStudioError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:          # `handstudio info | head`
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:           # a file system error no loader turned into words
        where = exc.filename if exc.filename is not None else "error"
        print(f"{PROG}: error: {where}: {exc.strerror or exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
