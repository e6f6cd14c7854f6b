"""Helpers for the codec tests: bit-identical comparison, random register words with special
float32 patterns, a link that records what it is given."""

from __future__ import annotations

import struct

from hypothesis import strategies as st

#: float32 payloads worth hitting on purpose: quiet/signalling NaN, inf, -0, denormal, max
SPECIAL = [(0x7FC0, 0), (0xFFC0, 0), (0x7F80, 1), (0x7FBF, 0xFFFF), (0x7F80, 0), (0xFF80, 0),
           (0x8000, 0), (0, 1), (0x7F7F, 0xFFFF), (0xFFFF, 0xFFFF), (0x8000, 0)]


def same(a, b) -> bool:
    if isinstance(a, tuple | list) and isinstance(b, tuple | list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if type(a) is not type(b):
        return False
    if isinstance(a, float):
        return struct.pack(">d", a) == struct.pack(">d", b)
    return a == b


def words_for(n: int):
    """n random words, some pairs overwritten with special float32 patterns."""

    def overlay(words, specials):
        for i, pat in specials:
            if i + 1 < n:
                words[i:i + 2] = pat
        return words

    return st.builds(overlay, st.lists(st.integers(0, 0xFFFF), min_size=n, max_size=n),
                     st.lists(st.tuples(st.integers(0, n - 1), st.sampled_from(SPECIAL)),
                              max_size=4))


class RecordingLink:
    """The compiled link's two entry points, recording what they are given."""

    connected = True

    def __init__(self, reply_words, write_count: int = 6):
        self.reply, self.sent, self.write_count = reply_words, [], write_count

    def transact(self, words):
        self.sent.append(struct.pack(f">{len(words)}H", *words))
        return tuple(self.reply)

    def transact_bytes(self, body: bytes) -> bytearray:
        self.sent.append(bytes(body))
        self.reply_buffer[9:] = struct.pack(f">{len(self.reply)}H", *self.reply)
        return self.reply_buffer

    # the compiled path's: the words written into ``request`` from ``body_offset``
    body_offset = 17

    @property
    def request(self) -> bytearray:
        r = self.__dict__.get("_request")
        if r is None:
            r = self._request = bytearray(self.body_offset + 2 * self.write_count)
        return r

    @property
    def reply_buffer(self) -> bytearray:
        r = self.__dict__.get("_reply")
        if r is None:
            r = self._reply = bytearray(9 + 2 * len(self.reply))
        return r

    def transact_request(self) -> bytearray:
        return self.transact_bytes(self.request[self.body_offset:])
