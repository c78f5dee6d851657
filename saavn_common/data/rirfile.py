"""RIR wav encodings: float32 (real SoundSpaces trees, tiny) and the compact µ-law form of large generated trees.

The compact form is a standard WAVE file (format tag 7, G.711 µ-law, 8 bits, the same ``<r>_<s>.wav`` path) plus
one extra chunk, ``sscl``, holding the float32 peak the samples were normalised by; any wav reader decodes it (at
unit peak), saavn's loader multiplies the peak back. It is a quarter of float32 (1 byte a sample). µ-law's
logarithmic steps keep every sample within ~3 % of its value (about 36 dB SNR at every level over a 70 dB range),
which is what a spectrogram observation sees: tests/test_data_compact_rirs.py bounds the change of the log1p
spectrograms of real clips through real generated RIRs.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
from scipy.io import wavfile

ULAW_TAG = 7
SCALE_CHUNK = b"sscl"
_BIAS = 0x84


def _ulaw_table() -> np.ndarray:
    """The 256 G.711 µ-law code words decoded to 16-bit linear values (as every wav reader decodes them)."""
    u = ~np.arange(256, dtype=np.int32) & 0xFF
    exponent = (u >> 4) & 0x07
    mantissa = u & 0x0F
    mag = (((mantissa << 3) + _BIAS) << exponent) - _BIAS
    return np.where(u & 0x80, -mag, mag).astype(np.float64)


ULAW_DECODE = _ulaw_table()                  # code -> linear, in [-32124, 32124]
ULAW_PEAK = float(ULAW_DECODE.max())
_ORDER = np.argsort(ULAW_DECODE, kind="stable")
_SORTED = ULAW_DECODE[_ORDER]
_MIDS = (_SORTED[1:] + _SORTED[:-1]) / 2.0
_LIN_TO_CODE = _ORDER[np.searchsorted(_MIDS, np.arange(-32768, 32768, dtype=np.float64))].astype(np.uint8)


def ulaw_encode(x: np.ndarray) -> tuple[np.ndarray, float]:
    """float (T, C) -> (uint8 codes (T, C), peak): each sample to the nearest µ-law level of x / peak."""
    x = np.asarray(x, np.float64)
    # the peak as the file stores it (float32), so decode(encode(x)) equals a read of the written file bit for bit
    peak = float(np.float32(np.max(np.abs(x)))) if x.size else 0.0
    if peak == 0.0:
        return np.full(x.shape, _LIN_TO_CODE[32768], np.uint8), 0.0
    # to the 16-bit linear grid first (µ-law's finest step is 8 of its units), then a 65 536-entry table
    lin = np.rint(np.clip(x * (ULAW_PEAK / peak), -ULAW_PEAK, ULAW_PEAK)).astype(np.int32)
    return _LIN_TO_CODE[lin + 32768], peak


def ulaw_decode(codes: np.ndarray, peak: float) -> np.ndarray:
    return (ULAW_DECODE[codes] * (peak / ULAW_PEAK)).astype(np.float32)


def ulaw_wav_bytes(x: np.ndarray, sr: int) -> bytes:
    """A (T, 2) float RIR as a µ-law WAVE file with its peak in an ``sscl`` chunk."""
    codes, peak = ulaw_encode(np.atleast_2d(np.asarray(x)).reshape(len(x), -1))
    ch = codes.shape[1]
    data = codes.tobytes()
    fmt = struct.pack("<HHIIHHH", ULAW_TAG, ch, sr, sr * ch, ch, 8, 0)
    chunks = [b"fmt " + struct.pack("<I", len(fmt)) + fmt,
              b"fact" + struct.pack("<II", 4, codes.shape[0]),
              SCALE_CHUNK + struct.pack("<If", 4, peak),
              b"data" + struct.pack("<I", len(data)) + data + (b"\0" if len(data) & 1 else b"")]
    body = b"WAVE" + b"".join(chunks)
    return b"RIFF" + struct.pack("<I", len(body)) + body


# (format tag, bits per sample) → little-endian sample dtype of the wav layouts read without scipy
_WAV_DTYPES = {(1, 16): "<i2", (1, 32): "<i4", (3, 32): "<f4", (3, 64): "<f8"}


def read_wav_samples(path: Path | str) -> tuple[int, np.ndarray]:
    """(rate, samples) exactly as ``scipy.io.wavfile.read`` returns them ((T, C), or (T,) for mono).

    A plain PCM-16/32 or float-32/64 RIFF file is parsed here from one read of the whole file — RIR misses are on
    the step's path and scipy's chunk-by-chunk reading costs several times more; anything else (other formats,
    odd or truncated chunks) goes to scipy, which reads it or raises as before. The compact µ-law RIRs of generated
    trees come back decoded, float32, at their stored peak.
    """
    with open(path, "rb") as fh:
        buf = fh.read()
    fmt = None
    peak = None
    if len(buf) >= 12 and buf[:4] == b"RIFF" and buf[8:12] == b"WAVE":
        pos = 12
        while pos + 8 <= len(buf):
            cid, size = struct.unpack_from("<4sI", buf, pos)
            body = pos + 8
            if cid == b"fmt " and size >= 16 and body + size <= len(buf):
                tag, channels, rate, _, align, bits = struct.unpack_from("<HHIIHH", buf, body)
                if tag == 0xFFFE and size >= 26:  # WAVE_FORMAT_EXTENSIBLE: the sub-format GUID starts with the tag
                    tag = struct.unpack_from("<H", buf, body + 24)[0]
                fmt = (tag, channels, rate, align, bits)
            elif cid == SCALE_CHUNK and size == 4 and body + 4 <= len(buf):
                peak = struct.unpack_from("<f", buf, body)[0]
            elif cid == b"data" and fmt and fmt[0] == ULAW_TAG and fmt[4] == 8 and fmt[1] >= 1:
                if body + size > len(buf) or size % fmt[1]:
                    break
                codes = np.frombuffer(buf, np.uint8, count=size, offset=body).reshape(-1, fmt[1])
                x = ulaw_decode(codes, ULAW_PEAK / 32768.0 if peak is None else peak)
                return int(fmt[2]), (x if fmt[1] > 1 else x[:, 0])
            elif cid == b"data":
                dtype = _WAV_DTYPES.get((fmt[0], fmt[4])) if fmt else None
                if (dtype is None or fmt[1] < 1 or fmt[3] != fmt[1] * fmt[4] // 8 or body + size > len(buf)
                        or size % fmt[3]):
                    break
                x = np.frombuffer(buf, dtype=dtype, count=size // np.dtype(dtype).itemsize, offset=body)
                return int(fmt[2]), (x.reshape(-1, fmt[1]) if fmt[1] > 1 else x)
            pos = body + size + (size & 1)
    return wavfile.read(path)


def wav_frames(path: Path | str) -> int:
    """Sample frames in a wav file from its header alone (data size / block align), any encoding saavn writes."""
    with open(path, "rb") as fh:
        head = fh.read(512)
    pos, align = 12, 0
    if head[:4] != b"RIFF" or head[8:12] != b"WAVE":
        raise ValueError(f"{path}: not a RIFF/WAVE file")
    while pos + 8 <= len(head):
        cid, size = struct.unpack_from("<4sI", head, pos)
        if cid == b"fmt " and pos + 8 + 16 <= len(head):
            align = struct.unpack_from("<H", head, pos + 8 + 12)[0]
        elif cid == b"data":
            if not align:
                break
            return size // align
        pos += 8 + size + (size & 1)
    raise ValueError(f"{path}: no fmt/data chunk in the first 512 bytes")
