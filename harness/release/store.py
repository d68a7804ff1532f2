"""The release store: ``blendbench release tag NAME [ARTIFACT_DIR]``, ``release list``, ``release show NAME``.

A release is a named set of artifact files: each file is kept once, by its sha256, under
``<store>/objects/<sha[:2]>/<sha>`` (two releases sharing a file share its bytes), and the release itself is
``<store>/releases/<NAME>.json``: the manifest (entries as ``blendbench export`` wrote them), the runtime
versions it was tagged with (onnxruntime, ai-edge-litert, ...), the timing protocol, the machine's ISA, the
git commit and when. The store is ``.cache/releases/`` (gitignored) or ``$BLENDBENCH_RELEASES`` / ``--store``.
:func:`materialize` turns a release back into an artifact folder (files hard-linked from the store) that the
bench and the release A/B read like any export.
"""
from __future__ import annotations

import json
import os
import re
import shutil
from datetime import datetime, timezone
from pathlib import Path

from models.atomic import atomic_write
from models.errors import BadInput

REPO_ROOT = Path(__file__).resolve().parents[2]
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
# the runtimes a file's latency and outputs depend on (distribution names); a missing one is recorded as None
RUNTIMES = ("onnxruntime", "ai-edge-litert", "tflite-runtime", "torch", "onnx", "opencv-python-headless",
            "tinygrad")


def store_dir(store: str | Path | None = None) -> Path:
    return Path(store or os.environ.get("BLENDBENCH_RELEASES") or REPO_ROOT / ".cache" / "releases")


def runtime_versions() -> dict[str, str | None]:
    """The installed version of each of ``RUNTIMES`` (None when not installed in this interpreter)."""
    import importlib.metadata as md
    out = {}
    for dist in RUNTIMES:
        try:
            out[dist] = md.version(dist)
        except md.PackageNotFoundError:
            out[dist] = None
    return out


def _object(root: Path, sha: str) -> Path:
    return root / "objects" / sha[:2] / sha


def _release_path(root: Path, name: str) -> Path:
    if not NAME_RE.match(name or ""):
        raise BadInput(f"release name {name!r}: use letters, digits, '.', '_' or '-' (at most 64, not starting "
                       f"with a dot or dash)")
    return root / "releases" / f"{name}.json"


def tag(name: str, artifact_dir: str | Path = "artifacts", store: str | Path | None = None,
        force: bool = False) -> dict:
    """Keep every file of ``artifact_dir``'s (checked) manifest in the store and record release ``name``."""
    from quantization.manifest import load_manifest, sha256_file
    from harness.machine import machine_info
    from harness.timing.rows import TIMING_PROTOCOL
    root = store_dir(store)
    path = _release_path(root, name)
    if path.exists() and not force:
        raise BadInput(f"release {name!r} exists ({path}); pick another name or pass --force")
    src = Path(artifact_dir)
    manifest = load_manifest(src)          # sizes, sha256 and headers checked: BadInput on any problem
    for e in manifest["variants"]:
        for holder in (e, e.get("reference") if isinstance(e.get("reference"), dict) else None):
            if not holder or not holder.get("path") or (src / holder["path"]).is_dir():
                continue
            f = src / holder["path"]
            sha = holder.get("sha256") or sha256_file(f)
            dst = _object(root, sha)
            if not dst.is_file():
                dst.parent.mkdir(parents=True, exist_ok=True)
                tmp = dst.with_name(f".{sha}.tmp")
                shutil.copyfile(f, tmp)
                if sha256_file(tmp) != sha:
                    tmp.unlink()
                    raise BadInput(f"{f}: changed while it was copied into the release store")
                os.replace(tmp, dst)
            holder["object"] = sha
    m = machine_info()
    doc = {"name": name, "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
           "source": str(src.resolve()), "git_sha": manifest.get("git_sha"), "manifest": manifest,
           "runtimes": runtime_versions(), "timing_protocol": TIMING_PROTOCOL,
           "machine": {"cpu": m.get("cpu"), "isa": m.get("isa"), "cores_logical": m.get("cores_logical")}}
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, json.dumps(doc, indent=1) + "\n")
    return doc


def load_release(name: str, store: str | Path | None = None) -> dict:
    path = _release_path(store_dir(store), name)
    if not path.is_file():
        known = ", ".join(r["name"] for r in releases(store)) or "none"
        raise BadInput(f"release {name!r} not found in {path.parent} (tagged: {known})")
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise BadInput(f"{path}: unreadable release record ({e})") from None
    if not isinstance(doc, dict) or not isinstance((doc.get("manifest") or {}).get("variants"), list):
        raise BadInput(f"{path}: not a release record (no manifest variants)")
    return doc


def releases(store: str | Path | None = None) -> list[dict]:
    """Every tagged release, oldest first: ``{"name", "created", "files", "isa", "git_sha"}``."""
    folder = store_dir(store) / "releases"
    out = []
    for p in sorted(folder.glob("*.json")) if folder.is_dir() else []:
        try:
            doc = json.loads(p.read_text())
            out.append({"name": doc["name"], "created": doc["created"], "files": len(doc["manifest"]["variants"]),
                        "isa": (doc.get("machine") or {}).get("isa"), "git_sha": doc.get("git_sha")})
        except (OSError, ValueError, KeyError, TypeError):
            out.append({"name": p.stem, "created": "", "files": None, "isa": None, "git_sha": None,
                        "problem": "unreadable"})
    return sorted(out, key=lambda r: (r["created"], r["name"]))


def baseline(name: str | None = None, store: str | Path | None = None) -> dict | None:
    """Release ``name``, or the newest tagged one (None when the store holds none)."""
    if name:
        return load_release(name, store)
    ok = [r for r in releases(store) if not r.get("problem")]
    return load_release(ok[-1]["name"], store) if ok else None


def materialize(doc: dict, out: str | Path, store: str | Path | None = None) -> Path:
    """An artifact folder of release ``doc`` (its manifest, each file hard-linked from the store, or copied)."""
    from quantization.manifest import write_manifest
    root, out = store_dir(store), Path(out)
    manifest = json.loads(json.dumps(doc["manifest"]))
    for e in manifest["variants"]:
        for holder in (e, e.get("reference") if isinstance(e.get("reference"), dict) else None):
            if not holder or not holder.get("object"):
                continue
            src, dst = _object(root, holder.pop("object")), out / holder["path"]
            if not src.is_file():
                raise BadInput(f"release {doc['name']!r}: {holder['path']} ({src.name[:12]}) missing from {root}")
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.unlink(missing_ok=True)
            try:
                os.link(src, dst)
            except OSError:
                shutil.copyfile(src, dst)
    write_manifest(out, manifest)
    return out


def describe_release(doc: dict) -> str:
    """``release show``: the release's provenance and one line per file."""
    rt = ", ".join(f"{k} {v}" for k, v in doc.get("runtimes", {}).items() if v)
    lines = [f"release {doc['name']}: {len(doc['manifest']['variants'])} files, tagged {doc['created']} from "
             f"{doc.get('source')} (git {str(doc.get('git_sha') or '–')[:12]})",
             f"machine: {(doc.get('machine') or {}).get('cpu')} (isa {(doc.get('machine') or {}).get('isa')}); "
             f"timing protocol {doc.get('timing_protocol')}", f"runtimes: {rt or '–'}"]
    for e in doc["manifest"]["variants"]:
        lines.append(f"  {e['name']:40} {e['sha256'][:12]}  {e['bytes']:>10,} bytes  {e['path']}")
    return "\n".join(lines)
