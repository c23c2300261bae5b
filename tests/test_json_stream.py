"""The incremental JSON splitter under the partial reads and junk a TCP stream can deliver."""

import json
import random

import pytest

from harvestd.drivers.json_stream import JsonParseError, JsonStreamDecoder, JsonStreamOverflow

MESSAGES = [
    {"jsonrpc": "2.0", "id": 1, "result": 0},
    {"s": 'brace } in { string "quoted" \\ back', "u": "température ✓"},
    [{"jsonrpc": "2.0", "id": 2, "method": "m", "params": [[1, 2], {"a": []}]}],
    {"nested": {"deep": [[[{"x": 1}]]]}},
]


def encoded(separator: bytes) -> bytes:
    return separator.join(json.dumps(m, ensure_ascii=False).encode() for m in MESSAGES)


@pytest.mark.parametrize("separator", [b"", b"\n", b" \r\n\t"])
def test_every_split_point_gives_the_same_messages(separator):
    stream = encoded(separator)
    rng = random.Random(7)
    for _ in range(200):
        decoder = JsonStreamDecoder()
        cuts = sorted(rng.sample(range(1, len(stream)), k=rng.randint(1, 12)))
        out = []
        for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True):
            out += decoder.feed(stream[a:b])
        assert out == MESSAGES
        assert decoder.buffered == 0


def test_byte_at_a_time():
    decoder = JsonStreamDecoder()
    out = []
    for i, byte in enumerate(encoded(b"")):
        out += decoder.feed(bytes([byte]))
        if i < 5:
            assert out == []
    assert out == MESSAGES


def test_bad_message_is_reported_and_the_stream_goes_on():
    out = JsonStreamDecoder().feed(b'{"a": 1}{not json}garbage\n{"b": 2}{"n": NaN}[3]')
    assert out[0] == {"a": 1}
    assert isinstance(out[1], JsonParseError) and out[1].raw == b"{not json}"
    assert isinstance(out[2], JsonParseError) and b"garbage" in out[2].raw
    assert out[3] == {"b": 2}
    assert isinstance(out[4], JsonParseError) and "NaN" in out[4].message
    assert out[5] == [3]


def test_stray_text_waits_for_a_line_end_or_a_message():
    decoder = JsonStreamDecoder()
    assert decoder.feed(b"hel") == []
    out = decoder.feed(b'lo{"a": 1}')
    assert isinstance(out[0], JsonParseError) and out[0].raw == b"hello"
    assert out[1] == {"a": 1}


def test_an_endless_message_overflows_instead_of_buffering_forever():
    decoder = JsonStreamDecoder(max_message_bytes=1000)
    decoder.feed(b'{"x": "')
    with pytest.raises(JsonStreamOverflow):
        for _ in range(100):
            decoder.feed(b"a" * 100)


def test_a_message_completing_in_one_read_is_still_bounded():
    decoder = JsonStreamDecoder(max_message_bytes=1000)
    with pytest.raises(JsonStreamOverflow):
        decoder.feed(b'{"x": "' + b"a" * 5000 + b'"}')
