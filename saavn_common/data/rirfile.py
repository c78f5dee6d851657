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

import numpy as np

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
