"""Modbus register map of the collimator light source: addresses, scaling, units.

No standard Modbus map exists for collimators, so the map is data: a frozen dataclass
with a documented default (see docs/devices-collimator.md) that a bench config may
override key by key (`RegisterMap.from_dict`), so a real light source is used
without code changes.

Conventions
- Addresses are 0-based protocol addresses (the number sent in the Modbus PDU).
- Holding registers (read/write) hold set-points and commands; input registers
  (read-only) hold read-backs and the identity strings.
- Intensity is a fraction of full output in [0, 1]: ``fraction = counts * intensity_scale``.
- Temperature is a signed 16-bit count: ``degC = counts * temperature_scale_c``.
- Lamp hours is an unsigned 32-bit value over two registers in `word_order`
  (``"big"``: high word at the lower address): ``hours = counts * lamp_hours_scale_h``.
- Identity strings are ASCII, two characters per register, high byte first,
  NUL- or space-padded, `identity_length_regs` registers each (0: no identity registers).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

WORD_ORDERS: tuple[str, ...] = ("big", "little")

# Modbus exception codes -> (meaning, what to do).
MODBUS_EXCEPTIONS: dict[int, tuple[str, str]] = {
    1: ("illegal function", "The device does not support this request; check the register map"),
    2: ("illegal data address", "Check the register map (collimator.registers) against the manual"),
    3: ("illegal data value", "The value is outside what the device accepts; check scale factors"),
    4: ("device failure", "The light source reports an internal failure; check its front panel"),
    5: ("acknowledge (busy with a long command)", "Retry later"),
    6: ("device busy", "The device is busy; retry later or lengthen the timeout"),
    7: ("negative acknowledge", "The device refused the command; check its mode (local/remote)"),
    8: ("memory parity error", "The device memory is faulty; contact the vendor"),
    10: ("gateway path unavailable", "Check the Modbus gateway configuration"),
    11: (
        "gateway target did not respond",
        "Check the unit id and the serial line behind the gateway",
    ),
}

_ADDRESS_KEYS_HOLDING: tuple[str, ...] = (
    "intensity_setpoint",
    "shutter_command",
    "lamp_command",
    "fault_reset",
)
_ADDRESS_KEYS_INPUT: tuple[str, ...] = (
    "status_word",
    "intensity_readback",
    "temperature",
    "lamp_hours",
    "vendor",
    "model",
    "serial_number",
    "firmware",
)
_BIT_KEYS: tuple[str, ...] = (
    "bit_ready",
    "bit_warming_up",
    "bit_lamp_fault",
    "bit_over_temperature",
    "bit_shutter_open",
    "bit_lamp_on",
)
_IDENTITY_KEYS: tuple[str, ...] = ("vendor", "model", "serial_number", "firmware")


@dataclass(frozen=True)
class RegisterMap:
    """Where each collimator quantity lives and how its counts scale.

    Addresses are 0-based; see the module docstring for units and encodings.
    """

    # Holding registers (read/write): set-points and commands.
    intensity_setpoint: int = 0
    shutter_command: int = 1
    lamp_command: int = 2
    fault_reset: int = 3
    # Input registers (read-only): read-backs and identity.
    status_word: int = 0
    intensity_readback: int = 1
    temperature: int = 2
    lamp_hours: int = 3  # two registers: lamp_hours, lamp_hours + 1
    vendor: int = 16
    model: int = 24
    serial_number: int = 32
    firmware: int = 40
    identity_length_regs: int = 8
    # Scaling.
    intensity_scale: float = 1e-4  # fraction of full output per count (10000 counts = 100 %)
    temperature_scale_c: float = 0.1  # degC per count, signed 16-bit
    lamp_hours_scale_h: float = 0.1  # hours per count, unsigned 32-bit
    word_order: str = "big"  # 32-bit values: "big" = high word first
    # Status word bits (0 = least significant).
    bit_ready: int = 0
    bit_warming_up: int = 1
    bit_lamp_fault: int = 2
    bit_over_temperature: int = 3
    bit_shutter_open: int = 4
    bit_lamp_on: int = 5
    # Command values.
    shutter_open_value: int = 1
    shutter_closed_value: int = 0
    lamp_on_value: int = 1
    lamp_off_value: int = 0
    fault_reset_value: int = 1

    def __post_init__(self) -> None:
        problems = self.problems()
        if problems:
            raise ValueError("invalid collimator register map: " + "; ".join(problems))

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        """Every key a config table may set."""
        return tuple(f.name for f in fields(cls))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RegisterMap:
        """Default map with the keys of `d` overridden (e.g. a TOML `[collimator.registers]`).

        Unknown keys, wrong types and inconsistent maps raise `ValueError` naming the key.
        """
        known = {f.name: f for f in fields(cls)}
        values: dict[str, Any] = {}
        for key, value in d.items():
            if key not in known:
                raise ValueError(
                    f"unknown collimator register key {key!r}; valid keys: {', '.join(known)}"
                )
            default = getattr(cls, key)
            if isinstance(default, str):
                if not isinstance(value, str):
                    raise ValueError(f"register key {key!r} must be a string, got {value!r}")
            elif isinstance(default, float):
                if isinstance(value, bool) or not isinstance(value, int | float):
                    raise ValueError(f"register key {key!r} must be a number, got {value!r}")
                value = float(value)
            elif isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"register key {key!r} must be an integer, got {value!r}")
            values[key] = value
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        """All keys and values (the inverse of `from_dict`)."""
        return {name: getattr(self, name) for name in self.keys()}

    def problems(self) -> list[str]:
        """Every inconsistency of the map, as ``"key: message"`` strings."""
        out: list[str] = []
        if self.word_order not in WORD_ORDERS:
            out.append(f"word_order: must be one of {WORD_ORDERS}, got {self.word_order!r}")
        if not 0 <= self.identity_length_regs <= 60:
            out.append(f"identity_length_regs: must be 0..60, got {self.identity_length_regs}")
        for key in ("intensity_scale", "temperature_scale_c", "lamp_hours_scale_h"):
            if not getattr(self, key) > 0:
                out.append(f"{key}: must be > 0, got {getattr(self, key)}")
        for table, spans in (("holding", self.holding_spans()), ("input", self.input_spans())):
            for key, (address, count) in spans.items():
                if address < 0 or address + count > 65536:
                    out.append(f"{key}: address {address} outside 0..65535")
            out.extend(_overlaps(table, spans))
        bits = {key: getattr(self, key) for key in _BIT_KEYS}
        for key, bit in bits.items():
            if not 0 <= bit <= 15:
                out.append(f"{key}: status bit must be 0..15, got {bit}")
        if len(set(bits.values())) != len(bits):
            out.append(f"bit_*: status bits must be distinct, got {bits}")
        for key in (
            "shutter_open_value",
            "shutter_closed_value",
            "lamp_on_value",
            "lamp_off_value",
            "fault_reset_value",
        ):
            if not 0 <= getattr(self, key) <= 0xFFFF:
                out.append(f"{key}: must be a 16-bit value 0..65535, got {getattr(self, key)}")
        if self.shutter_open_value == self.shutter_closed_value:
            out.append("shutter_open_value: must differ from shutter_closed_value")
        if self.lamp_on_value == self.lamp_off_value:
            out.append("lamp_on_value: must differ from lamp_off_value")
        return out

    def holding_spans(self) -> dict[str, tuple[int, int]]:
        """Holding-register quantities as ``{key: (address, count)}``."""
        return {key: (getattr(self, key), 1) for key in _ADDRESS_KEYS_HOLDING}

    def input_spans(self) -> dict[str, tuple[int, int]]:
        """Input-register quantities as ``{key: (address, count)}`` (identity only if enabled)."""
        spans = {
            "status_word": (self.status_word, 1),
            "intensity_readback": (self.intensity_readback, 1),
            "temperature": (self.temperature, 1),
            "lamp_hours": (self.lamp_hours, 2),
        }
        if self.identity_length_regs:
            for key in _IDENTITY_KEYS:
                spans[key] = (getattr(self, key), self.identity_length_regs)
        return spans

    def intensity_to_counts(self, fraction: float) -> int:
        """Set-point counts for an intensity fraction (rounded to the nearest count)."""
        counts = round(fraction / self.intensity_scale)
        if not 0 <= counts <= 0xFFFF:
            raise ValueError(
                f"intensity {fraction} gives {counts} counts, outside 0..65535; "
                "check intensity_scale in the register map"
            )
        return counts

    def counts_to_intensity(self, counts: int) -> float:
        """Intensity fraction of a read-back count."""
        return counts * self.intensity_scale

    def counts_to_temperature_c(self, counts: int) -> float:
        """Temperature in degC of a (signed 16-bit) register value."""
        return to_int16(counts) * self.temperature_scale_c

    def temperature_c_to_counts(self, temperature_c: float) -> int:
        """Register value (two's complement) of a temperature in degC."""
        return from_int16(round(temperature_c / self.temperature_scale_c))

    def lamp_hours_to_regs(self, hours: float) -> list[int]:
        """The two registers of a lamp-hours value, in `word_order`."""
        return encode_u32(round(hours / self.lamp_hours_scale_h), self.word_order)

    def regs_to_lamp_hours(self, regs: Sequence[int]) -> float:
        """Lamp hours of the two registers read at `lamp_hours`."""
        return decode_u32(regs, self.word_order) * self.lamp_hours_scale_h

    def status_bits(self) -> dict[str, int]:
        """Status flag name (``ready``, ``warming_up``...) -> bit number."""
        return {key.removeprefix("bit_"): getattr(self, key) for key in _BIT_KEYS}

    def decode_status(self, word: int) -> dict[str, bool]:
        """Status word -> ``{flag name: bool}``."""
        return {name: bool(word >> bit & 1) for name, bit in self.status_bits().items()}

    def encode_status(self, **flags: bool) -> int:
        """Flags (``ready=True``...) -> status word; unnamed flags are 0."""
        bits = self.status_bits()
        word = 0
        for name, value in flags.items():
            if name not in bits:
                raise ValueError(f"unknown status flag {name!r}; known: {', '.join(bits)}")
            if value:
                word |= 1 << bits[name]
        return word


def _overlaps(table: str, spans: Mapping[str, tuple[int, int]]) -> list[str]:
    """Pairs of quantities sharing a register in one table."""
    out = []
    items = sorted(spans.items(), key=lambda kv: kv[1][0])
    for (key_a, (addr_a, n_a)), (key_b, (addr_b, _)) in zip(items, items[1:], strict=False):
        if addr_b < addr_a + n_a:
            out.append(f"{key_b}: {table} register {addr_b} overlaps {key_a} at {addr_a}")
    return out


def to_int16(value: int) -> int:
    """Unsigned 16-bit register -> signed integer."""
    return value - 0x10000 if value & 0x8000 else value


def from_int16(value: int) -> int:
    """Signed integer -> unsigned 16-bit register (two's complement)."""
    if not -0x8000 <= value <= 0x7FFF:
        raise ValueError(f"{value} does not fit a signed 16-bit register")
    return value & 0xFFFF


def encode_u32(value: int, word_order: str = "big") -> list[int]:
    """Unsigned 32-bit value -> two registers (``"big"``: high word first)."""
    if not 0 <= value <= 0xFFFFFFFF:
        raise ValueError(f"{value} does not fit an unsigned 32-bit value")
    hi, lo = value >> 16, value & 0xFFFF
    return [hi, lo] if word_order == "big" else [lo, hi]


def decode_u32(regs: Sequence[int], word_order: str = "big") -> int:
    """Two registers -> unsigned 32-bit value (``"big"``: high word first)."""
    if len(regs) != 2:
        raise ValueError(f"a 32-bit value needs 2 registers, got {len(regs)}")
    hi, lo = (regs[0], regs[1]) if word_order == "big" else (regs[1], regs[0])
    return (hi << 16) | lo


def encode_string(text: str, n_regs: int) -> list[int]:
    """ASCII text -> `n_regs` registers, two characters each, high byte first, NUL-padded."""
    raw = text.encode("ascii")
    if len(raw) > 2 * n_regs:
        raise ValueError(f"{text!r} is longer than {2 * n_regs} characters")
    raw = raw.ljust(2 * n_regs, b"\0")
    return [raw[i] << 8 | raw[i + 1] for i in range(0, len(raw), 2)]


def decode_string(regs: Sequence[int]) -> str:
    """Registers -> ASCII text (high byte first), NUL and trailing spaces removed."""
    raw = bytes(b for reg in regs for b in (reg >> 8 & 0xFF, reg & 0xFF))
    return raw.split(b"\0", 1)[0].decode("ascii", errors="replace").rstrip()
