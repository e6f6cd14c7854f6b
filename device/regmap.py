"""A register map: a set of non-overlapping signals, looked up by name or by (unit, address),
with the spans to transfer per block and the compiled codecs of those spans."""

from __future__ import annotations

import functools
from collections.abc import Iterable, Mapping

from .codec import _decode, _encode, _make_codec
from .signals import DType, RegisterMapError, Signal, Span, Table
from .spancodec import (
    InputDecoder,
    SpanCodec,
    command_layout,
    input_layout,
    inputs_exact,
    inputs_from_vector,
)


class RegisterMap:
    """A set of non-overlapping signals, looked up by name or by (unit, address).

    Overlaps are checked per (device, table, address); a signal without a device name (the
    native maps) is placed by its unit id instead.
    """

    def __init__(self, name: str, signals: Iterable[Signal]):
        self.name = name
        self.signals: tuple[Signal, ...] = tuple(
            sorted(signals, key=lambda s: (s.device, s.unit_id, s.table.value, s.address))
        )
        self._by_name = {}
        used: dict[tuple[int, int], str] = {}
        #: (device name, or the unit id of a signal without one; table; address) -> signal
        used_at: dict[tuple[str | int, Table, int], str] = {}
        for s in self.signals:
            if s.name in self._by_name:
                raise RegisterMapError(f"{self.name}: signal {s.name} defined twice")
            if not 0 <= s.unit_id <= 255 or not 0 <= s.address or s.end > 0x10000:
                raise RegisterMapError(f"{s.name}: unit 0..255 and address 0..65535 required")
            if s.dtype is DType.FLOAT32 and s.scale != 1.0 and not s.device:
                raise RegisterMapError(f"{s.name}: float32 signals take scale 1")
            if (s.dtype is DType.BOOL) != s.table.is_bits:
                raise RegisterMapError(f"{s.name}: type {s.dtype.value} does not fit table "
                                       f"{s.table.value}")
            where = s.device or s.unit_id
            for a in range(s.address, s.end):
                if (where, s.table, a) in used_at:
                    at = f"device {s.device}" if s.device else f"unit {s.unit_id}"
                    raise RegisterMapError(
                        f"{s.name}: {at} {s.table.value} address {a} already used by "
                        f"{used_at[(where, s.table, a)]}"
                    )
                used_at[(where, s.table, a)] = s.name
                if not s.device and s.table is Table.HOLDING:
                    used[(s.unit_id, a)] = s.name
            self._by_name[s.name] = s
        self._owner = used
        self._owner_at = used_at
        self._codec = {s.name: (s.unit_id, s.address, _make_codec(s)) for s in self.signals}
        self._by_unit = {
            u: tuple(
                (s.name, s.address, s.end, self._codec[s.name][2])
                for s in self.signals
                if (s.device or s.unit_id) == u and s.table is Table.HOLDING
            )
            for u in {s.device or s.unit_id for s in self.signals}
        }
        self._span_codecs: dict = {}

    def __getitem__(self, name: str) -> Signal:
        try:
            return self._by_name[name]
        except KeyError:
            raise RegisterMapError(f"{self.name}: no signal named {name!r}") from None

    def __contains__(self, name: str) -> bool:
        return name in self._by_name

    def __iter__(self):
        return iter(self.signals)

    def owner(self, unit_id: int, address: int) -> str | None:
        """Name of the holding-register signal without a device name (the native maps' signals)
        that occupies (unit, address), or None."""
        return self._owner.get((unit_id, address))

    def owner_at(self, device: str | int, table: Table, address: int) -> str | None:
        """Name of the signal at ``address`` of ``table`` on ``device`` (a device name, or the
        unit id for signals without one), or None."""
        return self._owner_at.get((device, table, address))

    @property
    def device_names(self) -> tuple[str, ...]:
        """The device names the signals use, sorted (empty for the native maps)."""
        return tuple(sorted({s.device for s in self.signals if s.device}))

    @property
    def unit_ids(self) -> tuple[int, ...]:
        return tuple(sorted({s.unit_id for s in self.signals}))

    def block(self, block: str) -> tuple[Signal, ...]:
        return tuple(s for s in self.signals if s.block == block)

    def spans(self, block: str) -> tuple[Span, ...]:
        """Smallest covering span per unit of the signals of one block (gaps read as 0)."""
        out = []
        for u in self.unit_ids:
            sig = [s for s in self.signals if s.block == block and s.unit_id == u]
            if sig:
                start = min(s.address for s in sig)
                out.append(Span(u, start, max(s.end for s in sig) - start))
        return tuple(out)

    def command_spans(self) -> tuple[Span, ...]:
        return self.spans("command")

    def input_spans(self) -> tuple[Span, ...]:
        return self.spans("input")

    def config_spans(self) -> tuple[Span, ...]:
        return self.spans("config")

    def test_spans(self) -> tuple[Span, ...]:
        return self.spans("test")

    def span_codec(self, span: Span, block: str) -> SpanCodec:
        """The compiled codec of ``span`` for the signals of ``block`` inside it (cached)."""
        key = (span, block)
        c = self._span_codecs.get(key)
        if c is None:
            c = self._span_codecs[key] = SpanCodec(self, span, block)
        return c

    @functools.cached_property
    def _cmd_layout(self):
        return command_layout(self)

    @functools.cached_property
    def _in_compiled(self):
        lay = input_layout(self)
        if lay is None:
            return None, False, None
        return InputDecoder(lay), inputs_exact(self), inputs_from_vector

    @property
    def _in_exact(self) -> bool:
        return self._in_compiled[1]

    def input_decoder(self) -> InputDecoder | None:
        """The compiled decoder of the input spans, or None if the map lacks an input signal."""
        return self._in_compiled[0]

    def encode(self, values: Mapping[str, float | int]) -> dict[tuple[int, int], int]:
        """{signal name: engineering value} -> {(unit, address): word}."""
        out: dict[tuple[int, int], int] = {}
        codec = self._codec
        for name, v in values.items():
            try:
                unit, addr, c = codec[name]
            except KeyError:
                raise RegisterMapError(f"{self.name}: no signal named {name!r}") from None
            for i, w in enumerate(_encode(c, v)):
                out[(unit, addr + i)] = w
        return out

    def encode_into(
        self, images: Mapping[int, list[int]], values: Mapping[str, float | int]
    ) -> None:
        """Like :meth:`encode`, but writes the words into per-unit images (index = address)."""
        codec = self._codec
        for name, v in values.items():
            try:
                unit, addr, c = codec[name]
            except KeyError:
                raise RegisterMapError(f"{self.name}: no signal named {name!r}") from None
            w = _encode(c, v)
            img = images[unit]
            img[addr] = w[0]
            if len(w) == 2:
                img[addr + 1] = w[1]
            elif len(w) > 2:
                img[addr + 1 : addr + len(w)] = w[1:]

    def read_value(self, name: str, words, start: int = 0) -> int | float:
        """Decode signal ``name`` from a unit's words, ``words[0]`` being address ``start``."""
        try:
            _, addr, c = self._codec[name]
        except KeyError:
            raise RegisterMapError(f"{self.name}: no signal named {name!r}") from None
        return _decode(c, words, addr - start)

    def decode(
        self, unit_id: int, start: int, words: list[int] | tuple[int, ...]
    ) -> dict[str, int | float]:
        """Decode every holding-register signal of ``unit_id`` (a device name for a profile's
        signals) lying wholly inside words[start:start+len]."""
        end = start + len(words)
        return {
            name: _decode(c, words, a - start)
            for name, a, e, c in self._by_unit.get(unit_id, ())
            if start <= a and e <= end
        }

    def to_markdown(self) -> str:
        lines = [
            f"### Map `{self.name}`",
            "",
            "| unit | address | words | type | word order | scale | unit | access | block "
            "| signal | description |",
            "|---:|---:|---:|---|---|---:|---|---|---|---|---|",
        ]
        for s in self.signals:
            order = s.word_order.value if s.words == 2 else ""
            lines.append(
                f"| {s.unit_id} | {s.address} | {s.words} | {s.dtype.value} | {order} "
                f"| {s.scale:g} | {s.unit} | {s.access.value} | {s.block} "
                f"| `{s.name}` | {s.description} |"
            )
        lines.append("")
        lines.append(
            "Transfers per cycle: "
            + "; ".join(
                f"{blk} "
                + ", ".join(f"unit {p.unit_id} @{p.address}+{p.count}" for p in self.spans(blk))
                for blk in ("command", "input")
                if self.spans(blk)
            )
            + "."
        )
        return "\n".join(lines) + "\n"
