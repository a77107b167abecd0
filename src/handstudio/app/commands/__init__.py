"""Subcommands of `handstudio`: one module per command, registered in app.cli.COMMANDS.

Each module exposes `add_parser(subparsers)` (which must `set_defaults(run=run)`) and
`run(args) -> int`. Keep module-level imports light: no Qt, VTK or pyvista at import time.
"""

import signal
import sys


class cancel_on_sigint:
    """`with cancel_on_sigint(token, message):` a long command's Ctrl-C: the first press
    cancels `token` (engine.core.cancel.CancelToken: the work stops cleanly and keeps what it
    can) and prints `message` on stderr; a second press aborts at once (KeyboardInterrupt).
    The previous handler is restored on exit."""

    def __init__(self, token, message: str):
        self.token, self.message = token, message

    def _handler(self, signum, frame):
        if self.token.cancelled:
            raise KeyboardInterrupt
        self.token.cancel()
        print(f"\n{self.message} (Ctrl-C again to abort at once)...", file=sys.stderr)

    def __enter__(self):
        self.old = signal.signal(signal.SIGINT, self._handler)
        return self.token

    def __exit__(self, *exc):
        signal.signal(signal.SIGINT, self.old)


def check_finite(args, names, positive=(), nonnegative=()) -> None:
    """Refuse a NaN or infinite value of the float options `names` (attribute names of
    `args`, e.g. "l_skin" for --l-skin; None = not given), and a value <= 0 of those in
    `positive` or < 0 of those in `nonnegative`: argparse's float() takes "nan" and "inf",
    which would otherwise run (a training with --l-skin nan trained)."""
    import math

    from handstudio.engine.core.errors import HandStudioError

    for name in names:
        v = getattr(args, name, None)
        if v is None:
            continue
        flag = "--" + name.replace("_", "-")
        if not math.isfinite(v):
            raise HandStudioError(f"{flag} must be a finite number, got {v}")
        if name in positive and not v > 0:
            raise HandStudioError(f"{flag} must be positive, got {v:g}")
        if name in nonnegative and v < 0:
            raise HandStudioError(f"{flag} must be at least 0, got {v:g}")


class TableNames:
    """argparse `choices` that are the names of the format table's rows of `kinds`
    (engine.files.catalog), looked up when first asked: building the parser does not
    import the table (give the argument a metavar, so its help does not list them)."""

    def __init__(self, *kinds):
        self.kinds = kinds

    def names(self) -> tuple:
        from handstudio.engine.files.catalog import TABLE
        return TABLE.names(self.kinds)

    def __contains__(self, name) -> bool:
        return name in self.names()

    def __iter__(self):
        return iter(self.names())
