"""With ``loop.realtime.freeze_gc`` the collector is off only while the axis is enabled."""

from __future__ import annotations

import gc

from asmcd.axis import Disable
from tests.sil.conftest import SilStack


def test_the_collector_is_off_exactly_while_the_axis_is_enabled() -> None:
    stack = SilStack(loop={"realtime": {"freeze_gc": True}})
    try:
        stack.run_cycles(5)
        assert gc.isenabled()
        stack.enable()
        stack.run_cycles(2)
        assert not gc.isenabled()
        stack.request(Disable())
        stack.run_cycles(2)
        assert gc.isenabled()
    finally:
        stack.close()
        gc.enable()
