"""What machine a measurement ran on: the bench's and the report's machine block."""
from __future__ import annotations

import os
import platform
from pathlib import Path


def machine_info() -> dict:
    """CPU model, cores, memory, load average, OS and Python of this machine."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {"cpu": cpu, "cores_logical": os.cpu_count(), "cores_physical": None, "mem_gb": None,
            "loadavg": list(os.getloadavg()), "platform": platform.platform(), "python": platform.python_version()}
    try:
        import psutil
        info["cores_physical"] = psutil.cpu_count(logical=False)
        info["mem_gb"] = round(psutil.virtual_memory().total / 2**30, 1)
    except ImportError:
        pass
    return info
