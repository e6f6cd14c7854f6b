"""The register image: the words the emulator serves, per unit, and what may be read and written.

Below the rig (:mod:`.rig`) and beside the protocol errors (:mod:`.errors`): addresses and
encodings come only from the register map (:mod:`brakebench.device.registers`); what the words
mean (commands, injection, the plant's inputs) is the rig's.
"""

from __future__ import annotations

import operator

from brakebench.device import registers as R

from .errors import GATEWAY_TARGET, ILLEGAL_ADDRESS, ModbusError


class InputPacker:
    """Writes the input values into the register image with one codec call per input span
    (``brakebench.device.spancodec.SpanCodec``; the same words as ``encode_into``). ``ok``
    False: some span's gaps hold registers of another block, or the spans do not hold exactly
    the input values; then the caller encodes value by value."""

    def __init__(self, regmap: R.RegisterMap, names: tuple[str, ...]):
        self.names = names
        self.spans = []
        self.ok = True
        covered: list[str] = []
        for sp in regmap.input_spans():
            for a in range(sp.address, sp.address + sp.count):
                o = regmap.owner(sp.unit_id, a)
                if o is not None and regmap[o].block != "input":
                    self.ok = False
            codec = regmap.span_codec(sp, "input")
            covered += codec.names
            if not set(codec.names) <= set(names):
                self.ok = False
                continue
            pick = operator.itemgetter(*(names.index(n) for n in codec.names))
            self.spans.append((sp.unit_id, sp.address, sp.address + sp.count, codec.encode, pick))
        self.ok = self.ok and sorted(covered) == sorted(names)

    def pack_into(self, images, values) -> None:
        for u, start, end, encode, pick in self.spans:
            images[u][start:end] = encode(pick(values))


def _addresses(signals) -> frozenset[tuple[int, int]]:
    return frozenset((s.unit_id, a) for s in signals for a in range(s.address, s.end))


class RegisterImage:
    """The words of every unit of ``regmap`` (``words``: one list per unit, sized to its last
    signal's end), the writable addresses, and the blocks a write may touch. ``test_unit``
    False: the fault-injection unit answers exception 0B, as an unknown unit does."""

    def __init__(self, regmap: R.RegisterMap, input_names: tuple[str, ...], test_unit: bool,
                 command_names: tuple[str, ...]):
        self.regmap = regmap
        self.words: dict[int, list[int]] = {
            u: [0] * max(s.end for s in regmap if s.unit_id == u) for u in regmap.unit_ids}
        #: the master key's registers are the server's (modbus_tcp), not the image's
        self.writable = _addresses(s for s in regmap
                                   if s.access is not R.Access.R and s.block != "session")
        self.hidden_unit = None if test_unit else R.TEST_UNIT_ID
        self.command = _addresses(regmap.block("command"))
        self.test = _addresses(regmap.block("test"))
        self.config = _addresses(regmap.block("config"))
        self.packer = InputPacker(regmap, input_names)
        #: the command block as one span that one FC23/FC16 per cycle writes exactly:
        #: ((unit, address, count), decode, index of command, of heartbeat, pick currents);
        #: None when the map does not lay it out so
        self.command_span = None
        spans = regmap.command_spans()
        if len(spans) == 1:
            sp = spans[0]
            codec = regmap.span_codec(sp, "command")
            addrs = {(sp.unit_id, a) for a in range(sp.address, sp.address + sp.count)}
            if (set(command_names) | {"command", "heartbeat"} <= set(codec.names)
                    and addrs <= self.writable and addrs.isdisjoint(self.config)
                    and addrs.isdisjoint(self.test)):
                self.command_span = ((sp.unit_id, sp.address, sp.count), codec.decode,
                                     codec.index("command"), codec.index("heartbeat"),
                                     operator.itemgetter(*(codec.index(n)
                                                           for n in command_names)))

    def unit(self, unit: int) -> list[int]:
        """The words of ``unit``; exception 0B for a unit the image does not serve."""
        img = self.words.get(unit)
        if img is None or unit == self.hidden_unit:
            raise ModbusError(GATEWAY_TARGET, f"no unit {unit}")
        return img

    def check_read(self, unit: int, address: int, count: int) -> list[int]:
        """The words of ``unit`` when ``count`` registers from ``address`` lie in them."""
        img = self.words.get(unit)
        if img is None or unit == self.hidden_unit:
            raise ModbusError(GATEWAY_TARGET, f"no unit {unit}")
        if address + count > len(img):
            raise ModbusError(ILLEGAL_ADDRESS, f"unit {unit}: {address}+{count} past {len(img)}")
        return img

    def check_write(self, unit: int, address: int, n: int) -> list[int]:
        """The words of ``unit`` when its ``n`` registers from ``address`` are all writable."""
        img = self.unit(unit)
        if address + n > len(img) or any(
                (unit, a) not in self.writable for a in range(address, address + n)):
            raise ModbusError(ILLEGAL_ADDRESS, f"unit {unit}: {address}+{n} not writable")
        return img

    def write_values(self, values) -> None:
        """Encode engineering ``values`` {signal name: value} into the words."""
        self.regmap.encode_into(self.words, values)

    def value(self, name: str):
        """The engineering value the words hold for signal ``name``."""
        return self.regmap.read_value(name, self.words[self.regmap[name].unit_id])

    def pack_inputs(self, names: tuple[str, ...], values) -> None:
        """The input values (``names`` order) into the words."""
        if self.packer.ok:
            self.packer.pack_into(self.words, values)
        else:
            self.write_values(dict(zip(names, values, strict=True)))

    def put_nonfinite(self, name: str, code: int) -> None:
        """Signal ``name`` holds the float32 ``NONFINITE_F32[code]`` (an injected NaN / inf)."""
        sig = self.regmap[name]
        self.words[sig.unit_id][sig.address : sig.end] = R.float32_words_unchecked(
            sig, R.NONFINITE_F32[code])
