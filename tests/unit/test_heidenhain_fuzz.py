"""Arbitrary bytes from the line never raise out of read() and never become a position.

The oracle is an independent reading of the frame format (a regex over the whole
byte stream, any alignment): every ok=True position must be the value of some
valid, non-fault frame in what the device sent.
"""

from __future__ import annotations

import math
import re
import uuid

from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.heidenhain import HeidenhainNdEncoder
from drivers.nd_protocol import format_reply
from drivers.serialurl import create_link

_FRAME = re.compile(rb'(?=([+-])( *[0-9]*\.[0-9]*) [ "?][ <=>?][ SAGD]\r\n)')
SCALE_M_PER_UNIT = 1e-3

valid_frames = st.builds(
    lambda n, d, flags: format_reply(n / 10**d, d, sorting=flags[0], series=flags[1]),
    st.integers(-99_999_999, 99_999_999), st.integers(3, 5),
    st.tuples(st.sampled_from(" <=>?"), st.sampled_from(" SAGD")))
chunks = st.one_of(
    valid_frames,
    valid_frames,
    valid_frames,
    st.binary(max_size=24),
    valid_frames.map(lambda f: f[:12] + b"?" + f[13:]),
    valid_frames.map(lambda f: f[:12] + b'"' + f[13:]),
    valid_frames.flatmap(lambda f: st.integers(0, 16).map(lambda i: f[:i])),
    valid_frames.flatmap(lambda f: st.integers(0, 14).map(lambda i: f[:i] + b"\x00" + f[i + 1:])),
    st.sampled_from([b"\r\n", b"\n", b"\x02", b"\x13", b"\x11"]),
)


def valid_values_mm(stream: bytes) -> set[float]:
    values = set()
    for m in _FRAME.finditer(stream):
        sign, field = m.group(1), m.group(2)
        if len(field) != 10 or not re.fullmatch(rb" *[0-9]*\.[0-9]*", field) \
                or not re.search(rb"[0-9]", field):
            continue
        value = float(field.strip())
        values.add(-value if sign == b"-" else value)
    return values


per_cycle = st.one_of(chunks.map(lambda c: [c]), chunks.map(lambda c: [c]),
                      st.lists(chunks, max_size=4))


@settings(max_examples=300, deadline=None)
@given(st.lists(per_cycle, max_size=30), st.sampled_from([0.004, 0.01]))
def test_arbitrary_bytes_never_raise_and_never_give_a_foreign_position(
        schedule: list[list[bytes]], period_s: float) -> None:
    link = create_link(f"fuzz-{uuid.uuid4().hex[:8]}")
    sent = bytearray()
    accepted_m: list[float] = []
    try:
        with HeidenhainNdEncoder(link.url, inch="convert") as enc:
            for k, cycle_chunks in enumerate(schedule):
                for chunk in cycle_chunks:
                    link.device_write(chunk)
                    sent += chunk
                sample = enc.read(k * period_s)
                link.device_read()
                if sample.ok:
                    assert math.isfinite(sample.position_m)
                    accepted_m.append(sample.position_m)
                else:
                    assert sample.status != "ok"
            stats = enc.stats()
        assert stats["bytes_in"] == len(sent)
    finally:
        link.close()
    allowed = valid_values_mm(bytes(sent))
    allowed_m = {v * SCALE_M_PER_UNIT for v in allowed} | \
        {v * 25.4 * SCALE_M_PER_UNIT for v in allowed}
    for position_m in accepted_m:
        assert position_m in allowed_m
