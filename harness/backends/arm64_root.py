"""The arm64 Debian root that runs LiteRT's aarch64 wheel under qemu-user (the ``litert-arm64`` backend).

Phones run XNNPACK's ARM kernels, whose int8 arithmetic and requantization are not the x86 ones. This module
builds, under ``<runtimes>/arm64/`` (``harness.runtimes.runtimes_dir``, gitignored ``.cache/runtimes/``):

* ``root/``: Debian bookworm arm64 (minbase + python3, pip, ca-certificates). ``debootstrap --foreign``
  downloads the packages (``debs/`` keeps them for the next build) and the host's ``dpkg-deb`` + ``tar``
  unpack every one of them. No arm64 program runs during the build, so it needs no binfmt_misc registration
  and no chroot (neither is certain in a container); maintainer scripts are not run (nothing here needs them);
* ``site/``: ``pip install --target`` of numpy<2 and ai-edge-litert at the main environment's pin, run by
  the root's own python under qemu (aarch64 wheels). The host's pip configuration (``/etc/pip.conf``, its
  certificate) is seen inside: qemu's ``-L`` prefix falls back to the host's file where the root has none;
* ``views/<cpu>/``: the root seen with one CPU profile's /proc/cpuinfo (``view``);
* ``bin/python-<cpu>``: the launcher a worker runs: ``QEMU_CPU=<cpu> qemu-aarch64-static -L views/<cpu>
  root/usr/bin/python3.11`` with ``site/`` on PYTHONPATH. Every host path (the repository, the worker's job
  and its files) stays visible to the emulated process.

CPU profiles: qemu's ``cortex-a53`` (ARMv8.0, no dot product: the A55-class little core's int8 path without
``sdot``), ``cortex-a76`` (ARMv8.2 + dot product: a phone's big core; the default) and ``max`` (every feature
qemu emulates, i8mm included). ``BLENDBENCH_ARM64_CPU`` picks one for the backend.

Standard library only: the backend imports it inside the emulated interpreter too.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

from harness.runtimes import runtimes_dir

SUITE = "bookworm"                  # python3.11: the cp311 aarch64 wheels
PACKAGES = ("python3", "python3-pip", "ca-certificates")
LITERT_VERSION = "2.3.0"            # requirements/lock.txt's ai-edge-litert: the x86 rows' engine, same release
REQUIREMENTS = ("numpy<2", f"ai-edge-litert=={LITERT_VERSION}")
CPUS = ("cortex-a53", "cortex-a76", "max")
DEFAULT_CPU = "cortex-a76"
PYTHON = "usr/bin/python3.11"
DEFAULT_MIRROR = "http://deb.debian.org/debian"


def home() -> Path:
    return runtimes_dir() / "arm64"


def root() -> Path:
    return home() / "root"


def site() -> Path:
    return home() / "site"


def cpu() -> str:
    """The qemu CPU model the backend runs (``BLENDBENCH_ARM64_CPU``, default ``DEFAULT_CPU``)."""
    name = os.environ.get("BLENDBENCH_ARM64_CPU") or DEFAULT_CPU
    if name not in CPUS:
        raise ValueError(f"BLENDBENCH_ARM64_CPU={name!r}: one of {', '.join(CPUS)}")
    return name


def qemu() -> str | None:
    return shutil.which("qemu-aarch64-static") or shutil.which("qemu-aarch64")


def installed_version(dist: str = "ai-edge-litert") -> str | None:
    """Version of ``dist`` in ``site/`` (from its dist-info folder, no interpreter started); None if absent."""
    want = dist.replace("-", "_").lower()
    for info in site().glob("*.dist-info"):
        name, _, version = info.name[: -len(".dist-info")].partition("-")
        if name.lower() == want:
            return version
    return None


def ready() -> bool:
    return (root() / PYTHON).is_file() and installed_version() is not None


def missing_tools() -> list[str]:
    """What the build needs from the host and does not find (the apt packages of scripts/install.sh)."""
    need = {"qemu-aarch64-static": qemu(), "debootstrap": shutil.which("debootstrap"),
            "dpkg-deb": shutil.which("dpkg-deb"), "tar": shutil.which("tar")}
    return [k for k, v in need.items() if not v]


# mrs x0, midr_el1; ret: the emulated CPU's own identification register, read at EL0 (the kernel ABI qemu-user
# emulates), so the view's /proc/cpuinfo says what qemu's model is rather than what someone typed in
_READ_MIDR = """import ctypes, mmap, struct
m = mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
m.write(struct.pack("<II", 0xD5380000, 0xD65F03C0))
print(hex(ctypes.CFUNCTYPE(ctypes.c_uint64)(ctypes.addressof(ctypes.c_char.from_buffer(m)))()))"""


def cpuinfo_text(midr: int, n: int) -> str:
    """An aarch64 kernel's /proc/cpuinfo for ``n`` cores of the CPU whose MIDR_EL1 is ``midr`` (pure)."""
    fields = (("CPU implementer", f"0x{midr >> 24 & 0xFF:02x}"), ("CPU architecture", "8"),
              ("CPU variant", f"0x{midr >> 20 & 0xF:x}"), ("CPU part", f"0x{midr >> 4 & 0xFFF:03x}"),
              ("CPU revision", str(midr & 0xF)))
    return "".join(f"processor\t: {i}\n" + "".join(f"{k}\t: {v}\n" for k, v in fields) + "\n" for i in range(n))


# what a view links from the root: the loader, libraries, python and /etc. Not /tmp, /dev, /home, ...: a path
# under a linked folder realpath()s into the root (readlink of the link), where a host-only file is not found
# (pip's temporary folders under /tmp were), so the rest stays the host's
VIEW_LINKS = ("usr", "bin", "sbin", "lib", "etc")


def _in_root(args: list[str], cpu_name: str = DEFAULT_CPU, **kw) -> subprocess.CompletedProcess:
    """The root's python under qemu with the root itself as the prefix (the build's steps: no view yet)."""
    return subprocess.run([qemu() or "qemu-aarch64-static", "-cpu", cpu_name, "-L", str(root()),
                           str(root() / PYTHON), *args], **kw)


def view(cpu_name: str) -> Path:
    """The ``-L`` prefix of one CPU profile: links to the root's folders, and a /proc of its own holding only
    the CPU's cpuinfo. XNNPACK's cpuinfo library reads /proc/cpuinfo to know the core (qemu-user 7.2 passes
    the host's x86 file through, an empty one crashes it: SIGSEGV in LiteRT's first Interpreter); with it, it
    picks the kernels of that core (an A53 build's own GEMMs). The ISA features come from qemu's AT_HWCAP."""
    folder = home() / "views" / cpu_name
    info = folder / "proc" / "cpuinfo"
    if info.is_file():
        return folder
    folder.mkdir(parents=True, exist_ok=True)
    for name in VIEW_LINKS:
        if (root() / name).exists() and not (folder / name).is_symlink():
            (folder / name).symlink_to(root() / name)
    probe = _in_root(["-I", "-c", _READ_MIDR], cpu_name, check=True, capture_output=True, text=True).stdout.strip()
    info.parent.mkdir(exist_ok=True)
    tmp = info.with_name(".cpuinfo.tmp")
    tmp.write_text(cpuinfo_text(int(probe, 16), os.cpu_count() or 1))
    tmp.replace(info)
    return folder


def launcher(cpu_name: str | None = None) -> Path:
    """The interpreter path a worker runs for ``cpu_name`` (written when missing or stale)."""
    cpu_name = cpu_name or cpu()
    path = home() / "bin" / f"python-{cpu_name}"
    text = ("#!/bin/sh\n# LiteRT's aarch64 build under qemu-user (harness.backends.arm64_root)\n"
            f"export QEMU_CPU={cpu_name}\n"
            f'export PYTHONPATH="${{PYTHONPATH:+$PYTHONPATH:}}{site()}"\n'
            f'exec {qemu() or "qemu-aarch64-static"} -L {view(cpu_name)} {root() / PYTHON} "$@"\n')
    try:
        if path.read_text() == text:
            return path
    except OSError:
        pass
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    tmp.chmod(0o755)
    tmp.replace(path)
    return path


def mirror() -> str:
    """The host's Debian mirror (the first ``.../debian`` URI of /etc/apt/sources*), else deb.debian.org."""
    files = [Path("/etc/apt/sources.list"), *sorted(Path("/etc/apt/sources.list.d").glob("*.list")),
             *sorted(Path("/etc/apt/sources.list.d").glob("*.sources"))]
    for f in files:
        try:
            text = f.read_text()
        except OSError:
            continue
        for line in text.splitlines():
            if line.startswith(("URIs:", "deb ")):
                m = re.search(r"https?://\S+/debian/?(?=\s|$)", line)
                if m:
                    return m.group(0).rstrip("/")
    return DEFAULT_MIRROR


def _build_root(log) -> None:
    target, debs = root(), home() / "debs"
    for old in (target, home() / "views"):
        if old.exists():
            shutil.rmtree(old)
    debs.mkdir(parents=True, exist_ok=True)
    src = mirror()
    log(f"arm64: debootstrap --foreign {SUITE} arm64 from {src} -> {target}")
    subprocess.run(["debootstrap", "--foreign", "--arch=arm64", "--variant=minbase",
                    f"--include={','.join(PACKAGES)}", f"--cache-dir={debs}", SUITE, str(target), src],
                   check=True, stdout=subprocess.DEVNULL)
    archives = sorted((target / "var/cache/apt/archives").glob("*.deb"))
    log(f"arm64: unpacking {len(archives)} packages with the host's dpkg-deb")
    for deb in archives:
        data = subprocess.run(["dpkg-deb", "--fsys-tarfile", str(deb)], check=True, capture_output=True).stdout
        # keep the merged-/usr links (lib -> usr/lib) debootstrap made instead of replacing them by folders
        subprocess.run(["tar", "-C", str(target), "--keep-directory-symlink", "-xf", "-"], input=data, check=True)
    if not (target / PYTHON).is_file():
        raise RuntimeError(f"arm64: {target / PYTHON} missing after unpacking")


def setup(force: bool = False, log=print) -> bool:
    """Build the root and its packages; idempotent. True if something was done, False if already in place."""
    if ready() and not force:
        log(f"arm64: already set up at {home()} (ai-edge-litert {installed_version()}, "
            f"numpy {installed_version('numpy')})")
        return False
    lacking = missing_tools()
    if lacking:
        raise RuntimeError(f"{', '.join(lacking)} not installed (apt-get install qemu-user-static debootstrap)")
    if force or not (root() / PYTHON).is_file():
        _build_root(log)
    if force and site().exists():
        shutil.rmtree(site())
    log(f"arm64: pip install --target {site()} {' '.join(REQUIREMENTS)} (emulated)")
    _in_root(["-m", "pip", "install", "-q", "--disable-pip-version-check", "--upgrade", "--target", str(site()),
              *REQUIREMENTS], check=True)
    for name in CPUS:
        view(name)
    probe = subprocess.run([str(launcher(DEFAULT_CPU)), "-c", "import platform, ai_edge_litert.interpreter; "
                            "print(platform.machine())"], check=True, capture_output=True, text=True).stdout.strip()
    if probe != "aarch64" or not ready():
        raise RuntimeError(f"arm64: the emulated interpreter reports machine {probe!r}, ai-edge-litert "
                           f"{installed_version()} (want aarch64, {LITERT_VERSION})")
    log(f"arm64: ready (ai-edge-litert {installed_version()}, numpy {installed_version('numpy')}) -> "
        f"{launcher(DEFAULT_CPU)}")
    return True
