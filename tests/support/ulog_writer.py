"""A small writer of the ULog file format (PX4's docs/en/dev_log/ulog_file_format.md), for
tests: pyulog parses ULog files but cannot author a new one.

It writes the 16-byte file header, the flag bits 'B' (all zero: no appended data), one
format 'F' per topic, information 'I' and parameter 'P' messages in the definitions section,
then one add-logged 'A' per topic and its logged data 'D' messages, all in timestamp order.
Every number is little endian; fields are packed without alignment (the spec allows it).

A topic is a mapping field name -> array: shape (n,) for a scalar field, (n, m) for an array
field ``type[m] name``; ``timestamp`` (uint64, microseconds) must be one of them. Field types
are C names (``uint64_t``, ``float``, ``bool``, ...), given per field; a field without a type
is a ``float``.
"""

from __future__ import annotations

import struct
from collections.abc import Mapping
from pathlib import Path

import numpy as np

MAGIC = b"ULog\x01\x12\x35"
VERSION = 1
#: C type -> struct code (little endian, no padding)
CODES = {
    "int8_t": "b",
    "uint8_t": "B",
    "int16_t": "h",
    "uint16_t": "H",
    "int32_t": "i",
    "uint32_t": "I",
    "int64_t": "q",
    "uint64_t": "Q",
    "float": "f",
    "double": "d",
    "bool": "?",
    "char": "c",
}

Topic = Mapping[str, np.ndarray]


def _message(kind: str, payload: bytes) -> bytes:
    """One message: uint16 size (payload only), uint8 type, payload."""
    if len(payload) > 0xFFFF:
        raise ValueError(f"ULog message {kind!r} too long ({len(payload)} bytes)")
    return struct.pack("<HB", len(payload), ord(kind)) + payload


def _key_value(c_type: str, name: str, value: object) -> bytes:
    """The key/value body of an 'I' or 'P' message: uint8 key_len, key, value bytes."""
    if c_type == "char":
        raw = str(value).encode()
        key = f"char[{len(raw)}] {name}".encode()
    else:
        raw = struct.pack("<" + CODES[c_type], value)
        key = f"{c_type} {name}".encode()
    return struct.pack("<B", len(key)) + key + raw


class ULogWriter:
    """Collects definitions and topics, then :meth:`write` s the file."""

    def __init__(self, start_us: int = 0) -> None:
        self.start_us = int(start_us)
        self.info: list[tuple[str, str, object]] = []
        self.params: list[tuple[str, str, object]] = []
        self.topics: list[tuple[str, int, Topic, Mapping[str, str]]] = []

    def add_info(self, name: str, value: str | int, c_type: str = "char") -> None:
        self.info.append((c_type, name, value))

    def add_parameter(self, name: str, value: float | int) -> None:
        """A parameter: int32_t for a Python int, float otherwise (the two ULog allows)."""
        c_type = "int32_t" if isinstance(value, int) else "float"
        self.params.append((c_type, name, value))

    def add_topic(
        self, name: str, data: Topic, types: Mapping[str, str] | None = None, multi_id: int = 0
    ) -> None:
        if "timestamp" not in data:
            raise ValueError(f"topic {name}: no timestamp field")
        self.topics.append((name, multi_id, data, dict(types or {})))

    # ------------------------------------------------------------------ encoding

    @staticmethod
    def _fields(data: Topic, types: Mapping[str, str]) -> list[tuple[str, str, int]]:
        """(name, C type, array length or 0), timestamp first."""
        names = ["timestamp", *(n for n in data if n != "timestamp")]
        out = []
        for n in names:
            arr = np.asarray(data[n])
            c_type = "uint64_t" if n == "timestamp" else types.get(n, "float")
            out.append((n, c_type, arr.shape[1] if arr.ndim == 2 else 0))
        return out

    def _format(self, name: str, fields: list[tuple[str, str, int]]) -> bytes:
        body = "".join(f"{t}[{m}] {n};" if m else f"{t} {n};" for n, t, m in fields)
        return _message("F", f"{name}:{body}".encode())

    @staticmethod
    def _records(msg_id: int, data: Topic, fields: list[tuple[str, str, int]]) -> list:
        """(timestamp, 'D' message bytes) per sample."""
        code = "<H" + "".join(f"{m}{CODES[t]}" if m else CODES[t] for _, t, m in fields)
        packer = struct.Struct(code)
        cols = [np.asarray(data[n]) for n, _, _ in fields]
        py = [c.tolist() for c in cols]
        out = []
        for i in range(len(cols[0])):
            values: list[object] = [msg_id]
            for (_, t, m), col in zip(fields, py, strict=True):
                v = col[i]
                if t == "bool":
                    v = [bool(e) for e in v] if m else bool(v)
                values += v if m else [v]
            out.append((int(py[0][i]), _message("D", packer.pack(*values))))
        return out

    def to_bytes(self) -> bytes:
        parts = [MAGIC, struct.pack("<BQ", VERSION, self.start_us)]
        parts.append(_message("B", bytes(16) + struct.pack("<3Q", 0, 0, 0)))
        layouts = [self._fields(d, t) for _, _, d, t in self.topics]
        seen: set[str] = set()
        for (name, _, _, _), fields in zip(self.topics, layouts, strict=True):
            if name not in seen:
                seen.add(name)
                parts.append(self._format(name, fields))
        parts += [_message("I", _key_value(*i)) for i in self.info]
        parts += [_message("P", _key_value(*p)) for p in self.params]
        records = []
        for msg_id, ((name, multi_id, data, _), fields) in enumerate(
            zip(self.topics, layouts, strict=True)
        ):
            parts.append(_message("A", struct.pack("<BH", multi_id, msg_id) + name.encode()))
            records += self._records(msg_id, data, fields)
        records.sort(key=lambda r: r[0])  # stable: ties keep topic order
        parts += [r[1] for r in records]
        return b"".join(parts)

    def write(self, path: str | Path) -> Path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(self.to_bytes())
        return p


__all__ = ["CODES", "MAGIC", "ULogWriter"]
