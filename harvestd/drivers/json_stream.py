"""Incremental splitting of a TCP byte stream into back-to-back JSON values.

ARCS JSON-RPC has no length prefix and no guaranteed newlines: messages are compact JSON objects sent
one after another, and a read may end anywhere inside one. The decoder scans only the bytes it has
not seen (keeping its place inside strings and nesting across reads), so a stream costs O(n), and it
bounds the size of one message so a hostile peer cannot make it buffer without limit. UTF-8
multi-byte sequences never contain ASCII bytes, so structural characters are found on raw bytes.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from typing import Any

# Bytes that change the scanner's state outside a string, and inside one.
_STRUCTURAL = re.compile(rb'[{}\[\]"]')
_IN_STRING = re.compile(rb'["\\]')
# Between messages, where the next non-whitespace byte is: searched in C, as the next `{` or `[` is, so that a
# peer streaming stray text up to the size bound does not cost a Python loop per byte.
_NOT_WHITESPACE = re.compile(rb"[^ \t\r\n]")


class JsonStreamOverflow(Exception):
    """One message grew past the size bound; the stream cannot be trusted to resynchronise."""


@dataclass(frozen=True)
class JsonParseError:
    """A complete but unparseable message (answered with -32700); the stream goes on after it."""

    raw: bytes
    message: str


def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-standard JSON constant {name}")


_decoder = json.JSONDecoder(parse_constant=_reject_constant)


class JsonStreamDecoder:
    """Feed bytes as they arrive; get back every value they complete, in order.

    Top-level values must be objects or arrays (JSON-RPC messages and batches). Anything else between
    messages (stray text) is reported as one `JsonParseError` up to the next `{` or `[`.
    """

    def __init__(self, max_message_bytes: int = 1 << 20) -> None:
        self._max = max_message_bytes
        self._buffer = bytearray()
        self._scan = 0  # bytes of the current message already scanned
        self._depth = 0
        self._in_string = False
        self._escape = False

    @property
    def buffered(self) -> int:
        return len(self._buffer)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Any | JsonParseError]:
        self._buffer += data
        out: list[Any | JsonParseError] = []
        while self._buffer:
            if self._depth == 0 and not self._in_string and not self._skip_to_message(out):
                break
            end = self._find_end()
            if (end is None and len(self._buffer) > self._max) or (end is not None and end > self._max):
                raise JsonStreamOverflow(f"a message exceeds {self._max} bytes")
            if end is None:
                break
            raw = bytes(self._buffer[:end])
            del self._buffer[:end]
            self._scan = 0
            try:
                out.append(_decoder.decode(raw.decode("utf-8")))
            except (ValueError, UnicodeDecodeError) as exc:
                out.append(JsonParseError(raw[:200], str(exc)))
            except RecursionError:  # within the size bound, but nested past what the parser can recurse into
                out.append(JsonParseError(raw[:200], "nested too deeply"))
        return out

    def _skip_to_message(self, out: list[Any | JsonParseError]) -> bool:
        """Drop whitespace and stray bytes before the next message; False when none has begun."""
        text = _NOT_WHITESPACE.search(self._buffer)
        start = len(self._buffer) if text is None else text.start()
        junk_end = min(
            (i for i in (self._buffer.find(b"{", start), self._buffer.find(b"[", start)) if i >= 0),
            default=len(self._buffer),
        )
        if junk_end > start:
            # Stray text at the end of the buffer may still be growing: wait for more, unless a line
            # break (which ends any stray text) or the size bound says it is complete.
            growing = junk_end == len(self._buffer) and junk_end - start <= self._max
            if growing and self._buffer.find(b"\n", start, junk_end) < 0:
                del self._buffer[:start]
                return False
            stray = bytes(self._buffer[start : min(junk_end, start + 200)])
            out.append(JsonParseError(stray, "expected a JSON object or array"))
        del self._buffer[:junk_end]
        return bool(self._buffer)

    def _find_end(self) -> int | None:
        """Index just past the current top-level value, or None when it is incomplete."""
        buf, i = self._buffer, self._scan
        while i < len(buf):
            if self._in_string:
                if self._escape:
                    self._escape = False
                    i += 1
                    continue
                m = _IN_STRING.search(buf, i)
                if m is None:
                    i = len(buf)
                    break
                i = m.end()
                if m.group() == b"\\":
                    self._escape = True
                else:
                    self._in_string = False
                continue
            m = _STRUCTURAL.search(buf, i)
            if m is None:
                i = len(buf)
                break
            i = m.end()
            ch = m.group()
            if ch == b'"':
                self._in_string = True
            elif ch in (b"{", b"["):
                self._depth += 1
            else:
                self._depth -= 1
                if self._depth <= 0:
                    self._depth = 0
                    return i
        self._scan = i
        return None
