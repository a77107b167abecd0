"""The long commands' Ctrl-C (app.commands.cancel_on_sigint): the first press cancels the
work's token and says so, a second one aborts at once, and the old handler comes back."""
from __future__ import annotations

import os
import signal

import pytest

from handstudio.app.commands import cancel_on_sigint
from handstudio.engine.core.cancel import CancelToken


def test_first_ctrl_c_cancels_the_second_aborts_and_the_handler_is_restored(capsys):
    before = signal.getsignal(signal.SIGINT)
    token = CancelToken()
    with pytest.raises(KeyboardInterrupt):
        with cancel_on_sigint(token, "stopping the work") as t:
            assert t is token
            os.kill(os.getpid(), signal.SIGINT)
            assert token.cancelled
            assert "stopping the work (Ctrl-C again to abort at once)" in capsys.readouterr().err
            os.kill(os.getpid(), signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is before
