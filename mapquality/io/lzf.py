"""LZF decompression (liblzf's format, as used by PCL's ``binary_compressed`` PCD).

The stream is a sequence of tokens; a control byte ``c`` starts each one:

* ``c < 32``: a literal run, copy the next ``c + 1`` bytes;
* otherwise a back-reference of length ``(c >> 5) + 2`` (when ``c >> 5 == 7`` the next byte adds to
  the length) starting ``((c & 31) << 8) + next_byte + 1`` bytes back in the output; the copied range
  may overlap the bytes being written (a repeating pattern).

The loop runs once per token (not per byte), each token copied with one slice assignment; PCD
payloads of ~1 MB decode in a fraction of a second.
"""

from __future__ import annotations

from mapquality.errors import MapFormatError


def lzf_decompress(data: bytes, out_len: int) -> bytes:
    """Decompress an LZF stream whose decompressed size is known.

    Args:
        data: the compressed bytes.
        out_len: the exact size of the decompressed data in bytes.

    Returns:
        ``out_len`` bytes.

    Raises:
        MapFormatError: the stream is corrupt, truncated, or decodes to a different size.
    """
    src = memoryview(bytes(data))
    n = len(src)
    out = bytearray(out_len)
    ip = 0
    op = 0
    try:
        while ip < n:
            ctrl = src[ip]
            ip += 1
            if ctrl < 32:
                ln = ctrl + 1
                if ip + ln > n or op + ln > out_len:
                    raise MapFormatError("LZF data is corrupt: a literal run overruns the buffer")
                out[op : op + ln] = src[ip : ip + ln]
                ip += ln
                op += ln
                continue
            ln = ctrl >> 5
            if ln == 7:
                ln += src[ip]
                ip += 1
            ref = op - ((ctrl & 0x1F) << 8) - src[ip] - 1
            ip += 1
            ln += 2
            if ref < 0 or op + ln > out_len:
                raise MapFormatError("LZF data is corrupt: a back-reference points outside the output")
            if ref + ln <= op:
                out[op : op + ln] = out[ref : ref + ln]
            else:  # overlapping copy: the last (op - ref) bytes repeat
                period = out[ref:op]
                reps = -(-ln // len(period))
                out[op : op + ln] = (period * reps)[:ln]
            op += ln
    except IndexError:
        raise MapFormatError("LZF data is truncated in the middle of a token") from None
    if op != out_len:
        raise MapFormatError(f"LZF data decodes to {op} bytes; expected {out_len}")
    return bytes(out)
