"""XNNPACK's int8 kernels on CPUs with AMX: deny the process the AMX tile permission.

On a CPU with AMX (this machine: Sapphire Rapids class), XNNPACK runs every int8 GEMM in its AMX
microkernel (``xnn_qs8_qc8w_[i]gemm_minmax_fp32_ukernel_16x64c4__avx512amx``: 16 rows x 64 output channels
per tile), whose fixed per-tile cost loses to fp32 on the landmark model's 8-48-channel layers at
128x128 (int8-static / fp32 p50 1.15 in the nightlies). A process whose ``arch_prctl(ARCH_REQ_XCOMP_PERM)``
fails gets XNNPACK's AVX512-VNNI int8 kernels instead (0.68 in ``research/int8_profile.py --no-amx``), the
kind of dot-product kernel the phones this harness stands in for run (no phone CPU has AMX). fp32 and fp16
files take the same AVX-512 float kernels either way. ``BLENDBENCH_XNNPACK_AMX=1`` keeps AMX.

Standard library only (ctypes, struct): the LiteRT worker imports it before its engine loads a file.
"""
from __future__ import annotations

import ctypes
import os
import platform
import struct

_denied = False


def amx_allowed() -> bool:
    return os.environ.get("BLENDBENCH_XNNPACK_AMX", "") == "1"


def int8_kernels() -> str:
    """Which int8 kernels the LiteRT workers run: "xnnpack-vnni" (AMX denied; the default) or "xnnpack-amx"
    (``BLENDBENCH_XNNPACK_AMX=1``: XNNPACK's own choice, AMX where the CPU has it). In the bench protocol and
    the per-op profile cache key."""
    return "xnnpack-amx" if amx_allowed() else "xnnpack-vnni"


def deny_amx() -> bool:
    """Install a seccomp filter answering arch_prctl(ARCH_REQ_XCOMP_PERM, ...) with EPERM (every other
    syscall allowed), once per process and before any XNNPACK delegate exists. False where it cannot
    apply (not Linux x86-64) or the filter cannot be installed; the engine then keeps its default kernels."""
    global _denied
    if _denied:
        return True
    if platform.system() != "Linux" or platform.machine() not in ("x86_64", "AMD64"):
        return False
    libc = ctypes.CDLL(None, use_errno=True)

    def insn(code, k, jt=0, jf=0):
        return struct.pack("HBBI", code, jt, jf, k)
    ld, jeq, ret = 0x20, 0x15, 0x06                          # BPF_LD|W|ABS, BPF_JMP|JEQ|K, BPF_RET|K
    prog = b"".join([insn(ld, 0), insn(jeq, 158, 0, 3),       # nr == SYS_arch_prctl
                     insn(ld, 16), insn(jeq, 0x1023, 0, 1),   # args[0] == ARCH_REQ_XCOMP_PERM
                     insn(ret, 0x00050000 | 1),               # SECCOMP_RET_ERRNO | EPERM
                     insn(ret, 0x7FFF0000)])                  # SECCOMP_RET_ALLOW
    buf = ctypes.create_string_buffer(prog)

    class Fprog(ctypes.Structure):
        _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.c_void_p)]
    fprog = Fprog(len(prog) // 8, ctypes.addressof(buf))
    # PR_SET_NO_NEW_PRIVS, then PR_SET_SECCOMP with SECCOMP_MODE_FILTER
    if libc.prctl(38, 1, 0, 0, 0) != 0 or libc.prctl(22, 2, ctypes.byref(fprog), 0, 0) != 0:
        return False
    _denied = True
    return True
