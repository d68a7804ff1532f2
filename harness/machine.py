"""What machine a measurement ran on: the bench's and the report's machine block."""
from __future__ import annotations

import os
import platform
from pathlib import Path

# CPU features the kernels pick their paths by: AVX-512 and VNNI decide XNNPACK's and ONNX Runtime's int8 and
# fp32 kernels on x86 (without VNNI, ONNX Runtime's u8 x s8 products go through saturating int16 sums), the
# dot-product extension on Arm.
ISA_FLAGS = ("avx2", "fma", "f16c", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_int8",
             "asimddp", "i8mm")
# what makes two runs' latencies comparable: the same CPU with the same features and cores
FINGERPRINT = ("cpu", "isa", "cores_logical")


def _cpuinfo() -> tuple[str | None, str]:
    """(model name, the ISA_FLAGS present, space-separated) from /proc/cpuinfo."""
    cpu, flags = None, set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, val = line.partition(":")
            key = key.strip()
            if key == "model name" and cpu is None:
                cpu = val.strip()
            elif key in ("flags", "Features") and not flags:
                flags = set(val.split())
    except OSError:
        pass
    return cpu, " ".join(f for f in ISA_FLAGS if f in flags)


def same_machine(a: dict | None, b: dict | None) -> bool:
    """Whether two machine blocks name the same CPU (model, features, cores); a field one of them lacks (runs
    stored before it was recorded) does not count against."""
    a, b = a or {}, b or {}
    return all(a[k] == b[k] for k in FINGERPRINT if a.get(k) is not None and b.get(k) is not None)


def machine_line(m: dict | None) -> str:
    """``AMD EPYC (avx2 fma f16c), 2 cores``: a machine block in a line."""
    m = m or {}
    isa = f" ({m['isa'] or 'none of the listed features'})" if m.get("isa") is not None else ""
    return f"{m.get('cpu', '?')}{isa}, {m.get('cores_logical', '?')} cores"


def machine_info() -> dict:
    """CPU model and features, cores, memory, load average, OS and Python of this machine."""
    cpu, isa = _cpuinfo()
    info = {"cpu": cpu or platform.processor() or platform.machine(), "isa": isa,
            "cores_logical": os.cpu_count(), "cores_physical": None, "mem_gb": None,
            "loadavg": list(os.getloadavg()), "platform": platform.platform(), "python": platform.python_version()}
    try:
        import psutil
        info["cores_physical"] = psutil.cpu_count(logical=False)
        info["mem_gb"] = round(psutil.virtual_memory().total / 2**30, 1)
    except ImportError:
        pass
    return info
