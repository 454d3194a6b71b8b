"""What ptxas made of a kernel: registers per thread from a cubin (no GPU, no CUDA tools needed).

Used by ``tools/perf/ptx_stats.py`` and ``tests/test_cuda_compile.py``: a kernel's register count
sets how many threads an SM holds, and a change that raises it can cost more than it saves
(the quad transform kernel at 96 registers ran 15 % slower than at 64 on an H100).
"""

from __future__ import annotations

import struct


def register_counts(cubin: bytes) -> dict[str, int]:
    """{kernel symbol: registers per thread} from a cubin's ``.nv.info`` EIATTR_REGCOUNT records
    (format 0x04, attribute 0x2f: symbol index, value)."""
    shoff = struct.unpack_from("<Q", cubin, 0x28)[0]
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", cubin, 0x3A)
    secs = [struct.unpack_from("<IIQQQQIIQQ", cubin, shoff + i * shentsize) for i in range(shnum)]

    def cstr(off):
        return cubin[off:cubin.index(b"\0", off)].decode()

    names = [cstr(secs[shstrndx][4] + s[0]) for s in secs]
    symtab, strtab = secs[names.index(".symtab")], secs[names.index(".strtab")]
    out = {}
    info = secs[names.index(".nv.info")]
    pos, end = info[4], info[4] + info[5]
    while pos < end:
        fmt, attr, size = struct.unpack_from("<BBH", cubin, pos)
        if fmt != 0x04:  # the other formats carry no size field past the 4-byte header
            pos += 4
            continue
        if attr == 0x2F:
            sym, val = struct.unpack_from("<II", cubin, pos + 4)
            out[cstr(strtab[4] + struct.unpack_from("<I", cubin, symtab[4] + 24 * sym)[0])] = val
        pos += 4 + size
    return out
