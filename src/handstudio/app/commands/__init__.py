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
