"""OpenCL platform/device discovery shared by the OpenCL backends.

Enumeration goes straight to the ICD loader (``libOpenCL.so.1``) through
ctypes: no OpenCV or tinygrad import, no ``clinfo`` binary needed, and a
machine without a loader or without any platform yields an empty list rather
than an exception. :func:`list_devices` runs that enumeration in a short child
process (this file run as a script, stdlib only), so a broken ICD that crashes
inside ``clGetPlatformIDs`` gives a reason instead of killing the caller, and
the caller's own OpenCL runtime is not initialized before the backend has set
its environment (PoCL reads its thread count once, at platform init).

Device choice: ``BLENDBENCH_OPENCL_DEVICE`` (or the ``spec`` argument) is one of
``gpu`` / ``cpu`` / ``accelerator`` (first device of that type), ``P:D``
(platform index, device index), or a case-insensitive substring of the device
or platform name. Default: the first GPU, else the first device of any type
(PoCL's CPU device on our machines).

Compiled-kernel caches live under the project-local ``.cache/opencl/``;
:func:`configure_cache_env` points PoCL, OpenCV and tinygrad at it. It must run
before those libraries are imported (they read the variables at import or at
first device use).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import json
import os
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

CL_SUCCESS = 0
CL_DEVICE_NOT_FOUND = -1
CL_PLATFORM_NOT_FOUND_KHR = -1001

CL_PLATFORM_VERSION = 0x0901
CL_PLATFORM_NAME = 0x0902
CL_PLATFORM_VENDOR = 0x0903

CL_DEVICE_TYPE_CPU = 1 << 1
CL_DEVICE_TYPE_GPU = 1 << 2
CL_DEVICE_TYPE_ACCELERATOR = 1 << 3
CL_DEVICE_TYPE_ALL = 0xFFFFFFFF

CL_DEVICE_TYPE = 0x1000
CL_DEVICE_MAX_COMPUTE_UNITS = 0x1002
CL_DEVICE_NAME = 0x102B
CL_DEVICE_VENDOR = 0x102C
CL_DRIVER_VERSION = 0x102D
CL_DEVICE_VERSION = 0x102F
CL_DEVICE_EXTENSIONS = 0x1030

ENV_DEVICE = "BLENDBENCH_OPENCL_DEVICE"
PROJECT_ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class CLDevice:
    platform_index: int
    device_index: int           # index among all devices of its platform
    platform: str
    platform_vendor: str
    platform_version: str
    device: str
    device_vendor: str
    device_type: str            # "GPU" | "CPU" | "ACCELERATOR" | "OTHER"
    opencl_version: str         # CL_DEVICE_VERSION, e.g. "OpenCL 3.0 PoCL ..."
    driver_version: str
    compute_units: int
    fp16: bool                  # cl_khr_fp16 in the device's extensions
    extensions: tuple[str, ...]

    def summary(self) -> dict:
        """The fields every OpenCL row records (no extension list)."""
        d = asdict(self)
        d.pop("extensions")
        return d


def _load_libopencl():
    name = ctypes.util.find_library("OpenCL") or "libOpenCL.so.1"
    try:
        lib = ctypes.CDLL(name)
    except OSError:
        return None
    lib.clGetPlatformIDs.argtypes = [ctypes.c_uint32, ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_uint32)]
    lib.clGetPlatformIDs.restype = ctypes.c_int32
    lib.clGetPlatformInfo.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_size_t, ctypes.c_void_p,
                                      ctypes.POINTER(ctypes.c_size_t)]
    lib.clGetPlatformInfo.restype = ctypes.c_int32
    lib.clGetDeviceIDs.argtypes = [ctypes.c_void_p, ctypes.c_uint64, ctypes.c_uint32, ctypes.POINTER(ctypes.c_void_p),
                                   ctypes.POINTER(ctypes.c_uint32)]
    lib.clGetDeviceIDs.restype = ctypes.c_int32
    lib.clGetDeviceInfo.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_size_t, ctypes.c_void_p,
                                    ctypes.POINTER(ctypes.c_size_t)]
    lib.clGetDeviceInfo.restype = ctypes.c_int32
    return lib


def _info_str(fn, handle, param) -> str:
    size = ctypes.c_size_t()
    if fn(handle, param, 0, None, ctypes.byref(size)) != CL_SUCCESS or size.value == 0:
        return ""
    buf = ctypes.create_string_buffer(size.value)
    if fn(handle, param, size.value, buf, None) != CL_SUCCESS:
        return ""
    return buf.value.decode(errors="replace").strip()


def _info_uint(fn, handle, param, ctype) -> int:
    val = ctype()
    if fn(handle, param, ctypes.sizeof(val), ctypes.byref(val), None) != CL_SUCCESS:
        return 0
    return int(val.value)


def _type_name(bits: int) -> str:
    if bits & CL_DEVICE_TYPE_GPU:
        return "GPU"
    if bits & CL_DEVICE_TYPE_CPU:
        return "CPU"
    if bits & CL_DEVICE_TYPE_ACCELERATOR:
        return "ACCELERATOR"
    return "OTHER"


def list_devices(timeout: float = 60.0) -> tuple[list[CLDevice], str]:
    """All OpenCL devices on all platforms, plus a reason when the list is empty (enumerated in a child process)."""
    try:
        proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--json"], capture_output=True,
                              text=True, timeout=timeout, env=os.environ.copy())
    except subprocess.TimeoutExpired:
        return [], f"no OpenCL platform (device enumeration hung for {timeout:.0f} s)"
    if proc.returncode != 0:
        how = f"signal {-proc.returncode}" if proc.returncode < 0 else f"exit {proc.returncode}"
        tail = proc.stderr.strip().splitlines()[-1:] or [""]
        return [], f"no OpenCL platform (device enumeration crashed: {how}) {tail[0]}".strip()
    data = json.loads(proc.stdout)
    devices = [CLDevice(**{**d, "extensions": tuple(d["extensions"])}) for d in data["devices"]]
    return devices, data["reason"]


def enumerate_in_process() -> tuple[list[CLDevice], str]:
    """The ctypes enumeration itself (initializes the OpenCL runtime of this process)."""
    lib = _load_libopencl()
    if lib is None:
        return [], "no OpenCL platform (libOpenCL not found; install ocl-icd-libopencl1 and pocl-opencl-icd)"
    n = ctypes.c_uint32()
    err = lib.clGetPlatformIDs(0, None, ctypes.byref(n))
    if err != CL_SUCCESS or n.value == 0:
        return [], "no OpenCL platform" + ("" if err in (CL_SUCCESS, CL_PLATFORM_NOT_FOUND_KHR) else f" (clGetPlatformIDs error {err})")
    plats = (ctypes.c_void_p * n.value)()
    if lib.clGetPlatformIDs(n.value, plats, None) != CL_SUCCESS:
        return [], "no OpenCL platform (clGetPlatformIDs failed)"
    out: list[CLDevice] = []
    for pi, p in enumerate(plats):
        pname = _info_str(lib.clGetPlatformInfo, p, CL_PLATFORM_NAME)
        pvendor = _info_str(lib.clGetPlatformInfo, p, CL_PLATFORM_VENDOR)
        pversion = _info_str(lib.clGetPlatformInfo, p, CL_PLATFORM_VERSION)
        nd = ctypes.c_uint32()
        if lib.clGetDeviceIDs(p, CL_DEVICE_TYPE_ALL, 0, None, ctypes.byref(nd)) != CL_SUCCESS or nd.value == 0:
            continue
        devs = (ctypes.c_void_p * nd.value)()
        if lib.clGetDeviceIDs(p, CL_DEVICE_TYPE_ALL, nd.value, devs, None) != CL_SUCCESS:
            continue
        for di, d in enumerate(devs):
            exts = tuple(_info_str(lib.clGetDeviceInfo, d, CL_DEVICE_EXTENSIONS).split())
            out.append(CLDevice(
                platform_index=pi, device_index=di, platform=pname, platform_vendor=pvendor,
                platform_version=pversion,
                device=_info_str(lib.clGetDeviceInfo, d, CL_DEVICE_NAME),
                device_vendor=_info_str(lib.clGetDeviceInfo, d, CL_DEVICE_VENDOR),
                device_type=_type_name(_info_uint(lib.clGetDeviceInfo, d, CL_DEVICE_TYPE, ctypes.c_uint64)),
                opencl_version=_info_str(lib.clGetDeviceInfo, d, CL_DEVICE_VERSION),
                driver_version=_info_str(lib.clGetDeviceInfo, d, CL_DRIVER_VERSION),
                compute_units=_info_uint(lib.clGetDeviceInfo, d, CL_DEVICE_MAX_COMPUTE_UNITS, ctypes.c_uint32),
                fp16="cl_khr_fp16" in exts, extensions=exts))
    if not out:
        return [], "no OpenCL device (platforms found, but none lists a device)"
    return out, ""


def device_key(spec: str | None = None) -> str:
    """``platform|device|driver version`` of the device ``spec`` picks ("" when none): what outputs kept from
    an earlier run are keyed on besides the engine's version (a driver update must not reuse them)."""
    dev, _ = pick_device(spec)
    return f"{dev.platform}|{dev.device}|{dev.driver_version}" if dev is not None else ""


def pick_device(spec: str | None = None, devices: list[CLDevice] | None = None) -> tuple[CLDevice | None, str]:
    """The device to run on, or (None, reason). ``spec`` defaults to $BLENDBENCH_OPENCL_DEVICE."""
    reason = ""
    if devices is None:
        devices, reason = list_devices()
    if not devices:
        return None, reason
    spec = (spec if spec is not None else os.environ.get(ENV_DEVICE, "")).strip()
    if not spec:
        gpus = [d for d in devices if d.device_type == "GPU"]
        return (gpus or devices)[0], ""
    if spec.upper() in ("GPU", "CPU", "ACCELERATOR"):
        hits = [d for d in devices if d.device_type == spec.upper()]
    elif ":" in spec and all(part.isdigit() for part in spec.split(":", 1)):
        p, i = (int(x) for x in spec.split(":", 1))
        hits = [d for d in devices if (d.platform_index, d.device_index) == (p, i)]
    else:
        s = spec.lower()
        hits = [d for d in devices if s in d.device.lower()] or [d for d in devices if s in d.platform.lower()]
    if not hits:
        names = "; ".join(f"{d.platform_index}:{d.device_index} {d.device} ({d.device_type})" for d in devices)
        return None, f"no OpenCL device matches {ENV_DEVICE}={spec!r} (have: {names})"
    return hits[0], ""


def kernel_cache_dir() -> Path:
    """Project-local compiled-kernel cache root (``<repo>/.cache/opencl``)."""
    return Path(os.environ.get("BLENDBENCH_OPENCL_CACHE", PROJECT_ROOT / ".cache" / "opencl"))


def configure_cache_env() -> dict[str, str]:
    """Point PoCL / OpenCV / tinygrad kernel caches into :func:`kernel_cache_dir`; returns what was set.

    Variables already set by the user are left alone (and reported as they are).
    """
    root = kernel_cache_dir()
    wanted = {
        "POCL_CACHE_DIR": root / "pocl",                      # PoCL's compiled-kernel cache
        "OPENCV_OCL4DNN_CONFIG_PATH": root / "opencv-ocl4dnn",  # OpenCV DNN's auto-tuned conv configs
        "OPENCV_OPENCL_CACHE_DIR": root / "opencv",           # OpenCV's OpenCL program binary cache
        "CACHEDB": root / "tinygrad" / "cache.db",            # tinygrad's compiled-kernel sqlite cache
    }
    out: dict[str, str] = {}
    for var, path in wanted.items():
        if var not in os.environ:
            target = path.parent if var == "CACHEDB" else path
            target.mkdir(parents=True, exist_ok=True)
            os.environ[var] = str(path)
        out[var] = os.environ[var]
    return out


def configure_threads(threads: int) -> dict[str, str]:
    """Cap PoCL's CPU device at ``threads`` worker threads (ignored by GPU drivers); before OpenCL init."""
    out = {}
    for var in ("POCL_MAX_PTHREAD_COUNT", "POCL_CPU_MAX_CU_COUNT"):  # PoCL <= 3.x, PoCL >= 4
        os.environ.setdefault(var, str(int(threads)))
        out[var] = os.environ[var]
    return out


def opencl_runtime_initialized() -> bool:
    """True when this process already loaded an OpenCL vendor driver (so env set now may come too late)."""
    vendors = Path(os.environ.get("OCL_ICD_VENDORS", "/etc/OpenCL/vendors"))
    libs = {"libpocl"}
    if vendors.is_dir():
        for icd in vendors.glob("*.icd"):
            try:
                libs.add(Path(icd.read_text().strip()).name.split(".so")[0])
            except OSError:
                continue
    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return False
    return any(lib and lib in maps for lib in libs)


if __name__ == "__main__" and sys.argv[1:] == ["--json"]:
    found, why = enumerate_in_process()
    print(json.dumps({"devices": [asdict(d) for d in found], "reason": why}))
