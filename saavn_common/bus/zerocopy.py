"""msgpack without the big copies: the same bytes as ``msgpack.packb``, read back with binaries as views.

A weights message is ~32 MB of array data in ~100 binaries. ``msgpack.packb`` grows its buffer by doubling (a
copy per growth step) and ``msgpack.unpackb`` copies every binary into a new ``bytes``; on the shared 2-core
machine that was ~65 ms to pack and ~20 ms per subscriber to unpack. Here:

* :func:`packb` walks the maps and packs everything with msgpack except binaries of at least :data:`SPLIT` bytes,
  whose headers it writes itself; one ``b"".join`` then copies each array once into the message. The output is
  byte for byte ``msgpack.packb(obj, use_bin_type=True)`` (a test holds it to that).
* :func:`unpack_views` reads the subset msgpack-python writes (nil, bool, int, float, str, bin, array, map) and
  returns each binary as a read-only ``memoryview`` into the payload, so ``np.frombuffer`` wraps it without a copy.
  It is strict like ``msgpack.unpackb(raw=False, strict_map_key=True)``: truncation, trailing bytes, extension
  types, invalid UTF-8, non-string keys and nesting deeper than :data:`MAX_DEPTH` raise ``WireError("malformed")``.
"""

from __future__ import annotations

import struct
from typing import Any, Callable

import msgpack

from .codec import WireError

SPLIT = 4096          # binaries this large are joined by reference, smaller ones packed by msgpack
MAX_DEPTH = 32        # nesting of maps/arrays a message may have (ours: 4)

_U8, _U16, _U32, _U64 = struct.Struct(">B"), struct.Struct(">H"), struct.Struct(">I"), struct.Struct(">Q")
_I8, _I16, _I32, _I64 = struct.Struct(">b"), struct.Struct(">h"), struct.Struct(">i"), struct.Struct(">q")
_F32, _F64 = struct.Struct(">f"), struct.Struct(">d")


# --------------------------------------------------------------------------------------------- packing

def _map_header(n: int) -> bytes:
    if n < 16:
        return bytes((0x80 | n,))
    return b"\xde" + _U16.pack(n) if n < 1 << 16 else b"\xdf" + _U32.pack(n)


def _bin_header(n: int) -> bytes:
    if n < 1 << 8:
        return b"\xc4" + _U8.pack(n)
    return b"\xc5" + _U16.pack(n) if n < 1 << 16 else b"\xc6" + _U32.pack(n)


def _walk(obj: Any, out: list, small: list) -> None:
    """Append obj's encoding: small pieces to ``small`` (flushed into ``out`` before each big binary)."""
    if type(obj) is dict:
        small.append(_map_header(len(obj)))
        for k, v in obj.items():
            small.append(msgpack.packb(k, use_bin_type=True))
            _walk(v, out, small)
    elif isinstance(obj, (bytes, memoryview)) and (n := memoryview(obj).nbytes) >= SPLIT:
        small.append(_bin_header(n))
        out.append(b"".join(small))
        small.clear()
        out.append(obj)
    else:
        small.append(msgpack.packb(obj, use_bin_type=True))


def packb(obj: Any) -> bytes:
    """``msgpack.packb(obj, use_bin_type=True)``, copying every large binary exactly once."""
    out: list = []
    small: list = []
    _walk(obj, out, small)
    out.append(b"".join(small))
    return b"".join(out)


# --------------------------------------------------------------------------------------------- unpacking

class _Reader:
    __slots__ = ("buf", "pos", "end")

    def __init__(self, buf: memoryview) -> None:
        self.buf, self.pos, self.end = buf, 0, len(buf)

    def take(self, n: int) -> int:
        """Start offset of the next n bytes (which must exist)."""
        p = self.pos
        if n > self.end - p:
            raise WireError("malformed", "truncated msgpack message")
        self.pos = p + n
        return p

    def num(self, s: struct.Struct) -> Any:
        return s.unpack_from(self.buf, self.take(s.size))[0]

    def count(self, n: int, per: int) -> int:
        if n * per > self.end - self.pos:  # every element needs at least one byte: refuse absurd headers early
            raise WireError("malformed", "container larger than the message")
        return n

    def text(self, n: int) -> str:
        p = self.take(n)
        try:
            return str(self.buf[p:p + n], "utf-8")
        except UnicodeDecodeError:
            raise WireError("malformed", "invalid UTF-8 in a string") from None

    def value(self, depth: int) -> Any:
        b = self.buf[self.take(1)]
        if b <= 0x7f:
            return b
        if b >= 0xe0:
            return b - 0x100
        if 0x80 <= b <= 0x9f:
            return self.seq(b & 0x0f, b < 0x90, depth)
        if 0xa0 <= b <= 0xbf:
            return self.text(b & 0x1f)
        if b == 0xc0:
            return None
        if b in (0xc2, 0xc3):
            return b == 0xc3
        if 0xc4 <= b <= 0xc6:
            n = self.num((_U8, _U16, _U32)[b - 0xc4])
            p = self.take(n)
            return self.buf[p:p + n]
        if b in _NUMBERS:
            return self.num(_NUMBERS[b])
        if 0xd9 <= b <= 0xdb:
            return self.text(self.num((_U8, _U16, _U32)[b - 0xd9]))
        if 0xdc <= b <= 0xdf:
            return self.seq(self.num(_U16 if b in (0xdc, 0xde) else _U32), b >= 0xde, depth)
        raise WireError("malformed", f"msgpack type byte 0x{b:02x} is not used on this wire")

    def seq(self, n: int, is_map: bool, depth: int) -> Any:
        if depth >= MAX_DEPTH:
            raise WireError("malformed", f"nested deeper than {MAX_DEPTH}")
        if not is_map:
            return [self.value(depth + 1) for _ in range(self.count(n, 1))]
        out = {}
        for _ in range(self.count(n, 2)):
            k = self.value(depth + 1)
            if type(k) is not str:
                raise WireError("malformed", f"map key of type {type(k).__name__}")
            out[k] = self.value(depth + 1)
        return out


_NUMBERS = {0xca: _F32, 0xcb: _F64, 0xcc: _U8, 0xcd: _U16, 0xce: _U32, 0xcf: _U64,
            0xd0: _I8, 0xd1: _I16, 0xd2: _I32, 0xd3: _I64}


def unpack_views(data: bytes | bytearray | memoryview) -> Any:
    """One msgpack object from ``data``; binaries come back as read-only memoryviews into ``data``."""
    buf = memoryview(data)
    if buf.format != "B" or buf.ndim != 1:
        buf = buf.cast("B")
    r = _Reader(buf.toreadonly())
    obj = r.value(0)
    if r.pos != r.end:
        raise WireError("malformed", f"{r.end - r.pos} trailing bytes after the message")
    return obj


def as_bytes(data: Any, copy: bool = True) -> bytes | memoryview:
    """A payload as bytes; ``copy=False`` passes bytearray/memoryview through (views are taken read-only)."""
    if isinstance(data, bytes):
        return data
    if isinstance(data, (bytearray, memoryview)):
        if copy:
            return bytes(data)
        mv = memoryview(data)
        return mv if mv.format == "B" and mv.ndim == 1 else (mv.cast("B") if mv.c_contiguous else bytes(mv))
    to_bytes: Callable[[], bytes] | None = getattr(data, "to_bytes", None)  # zenoh.ZBytes, without importing zenoh
    if callable(to_bytes):
        return to_bytes()
    raise WireError("malformed", f"payload of type {type(data).__name__} is not bytes")
