"""At slow periods the daemon requests the encoder just before each deadline."""

from __future__ import annotations

import pytest

from asmcd.config import config_from_mapping
from asmcd.daemon import PREFETCH_MARGIN_S, encoder_lead_s
from drivers.nd_protocol import CharFrame, char_time_s
from tests.sil.conftest import SilStack

CHAR_S = char_time_s(38400, CharFrame(7, "E", 2))


@pytest.mark.parametrize(("period_s", "lead"), [(0.01, 0.0), (0.02, 0.0), (0.1, "auto"),
                                                (0.05, "auto")])
def test_the_lead_is_automatic_only_where_the_link_is_much_faster_than_the_loop(
        period_s: float, lead: object) -> None:
    stack = SilStack(period_s=period_s)
    try:
        link_s = stack.encoder.min_period_s()
        expected = 0.0 if lead == 0.0 else min(0.5 * period_s, link_s + PREFETCH_MARGIN_S)
        assert stack.daemon.encoder_lead_s == pytest.approx(expected)
    finally:
        stack.close()


def test_at_100_ms_each_cycle_uses_a_sample_latched_one_lead_earlier() -> None:
    stack = SilStack(period_s=0.1)
    try:
        stack.run_cycles(20)
        lead_s = stack.daemon.encoder_lead_s
        sample = stack.daemon.cycle.sample
        assert sample is not None and sample.ok
        age_s = stack.clock.now_s() - sample.stamp_s
        assert age_s == pytest.approx(lead_s - CHAR_S, abs=1e-9)
        assert stack.encoder.stats()["timeouts"] == 0
    finally:
        stack.close()


def test_configured_lead_wins_and_zero_switches_it_off() -> None:
    stack = SilStack(period_s=0.1)
    try:
        base = dict(stack.tables)
        for value, expected in ((0.0, 0.0), (0.04, 0.04)):
            loop = {**base["loop"], "encoder_lead_s": value}
            config = config_from_mapping({**base, "loop": loop})
            assert encoder_lead_s(config, stack.encoder) == expected
    finally:
        stack.close()

