"""Camera intrinsics given on the command line: the error says how many numbers it got."""
from __future__ import annotations

import pytest

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import parse_intrinsics


def test_wrong_count_of_intrinsics_says_how_many():
    with pytest.raises(HandStudioError) as e:
        parse_intrinsics("1,2,3")
    assert str(e.value).endswith("got 3"), str(e.value)
    assert "{" not in str(e.value)
