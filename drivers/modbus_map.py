"""Declarative Modbus register maps (``config/registers/*.yaml``), shared by driver and simulator.

A map names each register with its address, type (int16, uint16, int32, uint32), scale,
unit and access (``r`` or ``rw``). This module is the pure codec between engineering values
and 16-bit register words; it does no I/O besides reading the YAML file.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from evdispatch.errors import EvDispatchError


class RegisterMapError(EvDispatchError):
    """A register map file is invalid, or a value does not fit its register."""


#: type -> (struct code, number of 16-bit registers)
TYPES = {"int16": ("h", 1), "uint16": ("H", 1), "int32": ("i", 2), "uint32": ("I", 2)}
_RANGES = {
    "int16": (-(2**15), 2**15 - 1),
    "uint16": (0, 2**16 - 1),
    "int32": (-(2**31), 2**31 - 1),
    "uint32": (0, 2**32 - 1),
}


@dataclass(frozen=True)
class Register:
    """One named register (or register pair) of a map.

    Attributes
    ----------
    name : str
    address : int
        First register address (0-based, as on the wire).
    type : {"int16", "uint16", "int32", "uint32"}
    scale : float
        Engineering value = raw integer * scale.
    unit : str
    access : {"r", "rw"}
    description : str
    """

    name: str
    address: int
    type: str
    scale: float = 1.0
    unit: str = ""
    access: str = "r"
    description: str = ""

    @property
    def count(self) -> int:
        """Number of 16-bit registers."""
        return TYPES[self.type][1]

    @property
    def writable(self) -> bool:
        return self.access == "rw"

    def to_raw(self, value: float) -> int:
        """Scaled integer of an engineering value; RegisterMapError if it does not fit."""
        if value is None or not math.isfinite(value):
            raise RegisterMapError(f"{self.name}: value {value!r} is not a finite number")
        raw = round(value / self.scale)
        lo, hi = _RANGES[self.type]
        if not lo <= raw <= hi:
            raise RegisterMapError(
                f"{self.name}: {value} {self.unit} does not fit {self.type} with scale "
                f"{self.scale} (range {lo * self.scale:g}..{hi * self.scale:g})"
            )
        return raw

    def encode(self, value: float, word_order: str = "big") -> list[int]:
        """Register words of an engineering value."""
        data = struct.pack(">" + TYPES[self.type][0], self.to_raw(value))
        words = [int.from_bytes(data[i : i + 2], "big") for i in range(0, len(data), 2)]
        return words[::-1] if word_order == "little" else words

    def decode(self, words: list[int], word_order: str = "big") -> float:
        """Engineering value of register words."""
        if len(words) != self.count:
            raise RegisterMapError(f"{self.name}: expected {self.count} words, got {len(words)}")
        ws = list(words)[::-1] if word_order == "little" else list(words)
        data = b"".join(int(w & 0xFFFF).to_bytes(2, "big") for w in ws)
        raw = struct.unpack(">" + TYPES[self.type][0], data)[0]
        value = raw * self.scale
        return int(value) if self.scale == 1 else value


@dataclass(frozen=True)
class RegisterMap:
    """A device's register map.

    Attributes
    ----------
    name : str
    registers : dict of str to Register
        In address order.
    word_order : {"big", "little"}
    status_values : dict of int to str
    alarm_bits : dict of int to str
    """

    name: str
    registers: dict[str, Register]
    word_order: str = "big"
    status_values: dict[int, str] = field(default_factory=dict)
    alarm_bits: dict[int, str] = field(default_factory=dict)

    def __getitem__(self, name: str) -> Register:
        try:
            return self.registers[name]
        except KeyError:
            raise RegisterMapError(f"register map {self.name!r} has no register {name!r}") from None

    def require(self, names) -> None:
        """Raise RegisterMapError naming every register of ``names`` the map lacks."""
        missing = [n for n in names if n not in self.registers]
        if missing:
            raise RegisterMapError(
                f"register map {self.name!r} lacks required register(s): {', '.join(missing)}"
            )

    def blocks(self, names=None) -> list[tuple[int, int]]:
        """Contiguous ``(start, count)`` spans covering the registers ``names`` (default all),
        split where addresses have gaps: one read request per span."""
        regs = sorted(
            (self[n] for n in (names if names is not None else self.registers)),
            key=lambda r: r.address,
        )
        spans: list[list[int]] = []
        for r in regs:
            if spans and r.address == spans[-1][0] + spans[-1][1]:
                spans[-1][1] += r.count
            else:
                spans.append([r.address, r.count])
        return [(s, c) for s, c in spans]

    def decode_block(self, start: int, words: list[int], names=None) -> dict[str, float]:
        """Values of the registers of ``names`` (default: all inside the block) from words
        read starting at ``start``."""
        end = start + len(words)
        out = {}
        for r in self.registers.values():
            if names is not None and r.name not in names:
                continue
            if r.address >= start and r.address + r.count <= end:
                off = r.address - start
                out[r.name] = r.decode(words[off : off + r.count], self.word_order)
            elif names is not None:
                raise RegisterMapError(f"register {r.name} not inside block {start}..{end - 1}")
        return out

    def encode_block(self, values: dict[str, float]) -> tuple[int, list[int]]:
        """``(start, words)`` of one contiguous write of ``values`` (name -> engineering)."""
        regs = sorted((self[n] for n in values), key=lambda r: r.address)
        start = regs[0].address
        words: list[int] = []
        for r in regs:
            if r.address != start + len(words):
                raise RegisterMapError(
                    f"registers {', '.join(values)} are not contiguous: cannot write at once"
                )
            words.extend(r.encode(values[r.name], self.word_order))
        return start, words

    def status_name(self, value: int | None) -> str | None:
        return None if value is None else self.status_values.get(int(value), f"unknown({value})")

    def alarm_names(self, bits: int | None) -> list[str]:
        if not bits:
            return []
        return [name for bit, name in sorted(self.alarm_bits.items()) if bits >> bit & 1]

    def status_code(self, name: str) -> int:
        for code, n in self.status_values.items():
            if n == name:
                return code
        raise RegisterMapError(f"register map {self.name!r} has no status {name!r}")

    def alarm_bit(self, name: str) -> int:
        for bit, n in self.alarm_bits.items():
            if n == name:
                return 1 << bit
        raise RegisterMapError(f"register map {self.name!r} has no alarm {name!r}")


def parse_map(data: Any, source: str = "<map>") -> RegisterMap:
    """Build and check a RegisterMap from parsed YAML; RegisterMapError lists all problems."""
    problems: list[str] = []
    if not isinstance(data, dict):
        raise RegisterMapError(f"{source}: expected a mapping at the top level")
    unknown = set(data) - {"name", "word_order", "registers", "status_values", "alarm_bits"}
    if unknown:
        problems.append(f"unknown top-level key(s): {', '.join(sorted(unknown))}")
    word_order = data.get("word_order", "big")
    if word_order not in ("big", "little"):
        problems.append(f"word_order: {word_order!r} is not 'big' or 'little'")
    raw_regs = data.get("registers")
    regs: dict[str, Register] = {}
    if not isinstance(raw_regs, dict) or not raw_regs:
        problems.append("registers: expected a non-empty mapping name -> {address, type, ...}")
        raw_regs = {}
    allowed = {"address", "type", "scale", "unit", "access", "description"}
    for name, spec in raw_regs.items():
        where = f"registers.{name}"
        if not isinstance(spec, dict):
            problems.append(f"{where}: expected a mapping")
            continue
        extra = set(spec) - allowed
        if extra:
            problems.append(f"{where}: unknown key(s) {', '.join(sorted(extra))}")
        addr = spec.get("address")
        if not isinstance(addr, int) or isinstance(addr, bool) or not 0 <= addr <= 65535:
            problems.append(f"{where}.address: {addr!r} is not an integer 0..65535")
            continue
        typ = spec.get("type")
        if not isinstance(typ, str) or typ not in TYPES:
            problems.append(f"{where}.type: {typ!r} is not one of {', '.join(TYPES)}")
            continue
        scale = spec.get("scale", 1)
        if not isinstance(scale, (int, float)) or isinstance(scale, bool) or not scale > 0:
            problems.append(f"{where}.scale: {scale!r} is not a positive number")
            continue
        access = spec.get("access", "r")
        if access not in ("r", "rw"):
            problems.append(f"{where}.access: {access!r} is not 'r' or 'rw'")
            continue
        regs[name] = Register(
            name,
            addr,
            typ,
            float(scale),
            str(spec.get("unit", "")),
            access,
            str(spec.get("description", "")),
        )
    ordered = sorted(regs.values(), key=lambda r: r.address)
    for a, b in zip(ordered, ordered[1:], strict=False):
        if b.address < a.address + a.count:
            problems.append(f"registers {a.name} and {b.name} overlap at address {b.address}")
    tables = {}
    for key in ("status_values", "alarm_bits"):
        table = data.get(key, {}) or {}
        if not isinstance(table, dict) or not all(isinstance(k, int) for k in table):
            problems.append(f"{key}: expected a mapping of integers to names")
            table = {}
        if key == "alarm_bits" and any(not 0 <= k <= 15 for k in table):
            problems.append("alarm_bits: bit numbers must be 0..15")
        tables[key] = {int(k): str(v) for k, v in table.items()}
    if problems:
        raise RegisterMapError(
            f"{source}: {len(problems)} problem(s)\n" + "\n".join(f"  {p}" for p in problems)
        )
    return RegisterMap(
        str(data.get("name", Path(source).stem)),
        {r.name: r for r in ordered},
        word_order,
        tables["status_values"],
        tables["alarm_bits"],
    )


def load_map(path: str | Path) -> RegisterMap:
    """Read a register map YAML file (see ``config/registers/bess.yaml``)."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise RegisterMapError(f"cannot read register map {path}: {exc}") from None
    except yaml.YAMLError as exc:
        raise RegisterMapError(f"{path}: not valid YAML: {exc}") from None
    return parse_map(data, str(path))
