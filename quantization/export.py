"""Export registered models to every (selected) variant and write the manifest.

Determinism (same model, weights, calibration N/seed/method, same package
versions; measured by exporting twice into two directories): all eight
artifacts of the Mixer are byte-identical across runs. What it rests on: the
TorchScript ONNX exporter and onnxslim name nodes by module path, ORT's
calibration is a pure function of the feeds, ai-edge-quantizer's recipes are
deterministic, and litert-torch's flatbuffer carries no timestamp. Calibration
runs on one thread. Different package versions do not give the same bytes:
the manifest records them.

Converter chatter (litert-torch task lines, ai-edge-quantizer progress bars,
ORT calibration logs) goes to ``DIR/export.log``, not to the terminal.
"""
from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Iterator

from models.atomic import atomic_write, remove_stale_temp_files
from models.errors import BadInput
from models.registry import ModelSpec, get_model, load_checkpoint_module

from .calibration import CalibrationConfig, calibration_samples
from .manifest import MANIFEST, SCHEMA, load_manifest, sha256_bytes, sha256_file, write_manifest
from .float_layers import float_first
from .variants import MIXED, ExportJob, Variant, select

LOG = "export.log"
# (event, variant name, entry or None): event is "start" or "done"
ProgressFn = Callable[[str, str, dict | None], None]


def export_all(out_dir: str | Path, models: list[str | ModelSpec], checkpoint: str | Path | None = None,
               calib_n: int = 256, calib_seed: int = 0, method: str = "minmax", variants: str = "*",
               progress: bool | ProgressFn = True, reuse: bool = False) -> dict:
    """Write each model's selected variants into ``out_dir`` and return the manifest.

    ``models`` holds registered names or ModelSpec objects; ``checkpoint``
    overrides the shipped weights (one model only). Entries of an existing
    valid manifest that this run does not rebuild are kept. The manifest is
    rewritten (atomically) before the first artifact and after each one, so
    an export killed midway leaves only complete, listed artifacts (and
    stale temp files, removed by the next export).

    ``reuse``: an artifact already in ``out_dir`` whose manifest entry has the same ``build_key``
    (the checkpoint's sha256, the calibration, the converter versions and the source of
    ``quantization/`` and ``models/``: everything the bytes depend on, see the module docstring)
    and whose file still has its sha256 is kept instead of rebuilt (the nightly's default).
    """
    out = Path(out_dir)
    calib = CalibrationConfig(calib_n, calib_seed, method)
    chosen = select(variants)
    if not chosen:
        raise BadInput(f"--variants {variants!r} matches none of the format.precision keys")
    if checkpoint is not None and len(models) != 1:
        raise BadInput(f"--checkpoint {checkpoint}: give exactly one model with it, not {len(models)}")
    specs = [_spec(m) for m in models]
    out.mkdir(parents=True, exist_ok=True)
    remove_stale_temp_files(out)
    previous = _previous_entries(out)
    rebuilt = {v.name(spec.name) for spec in specs for v in chosen}
    kept = [e for e in previous if e["name"] not in rebuilt]
    created = datetime.now(timezone.utc).isoformat(timespec="seconds")
    git_sha = _git_sha()

    def save(entries: list[dict]) -> dict:
        manifest = {"schema": SCHEMA, "created": created, "git_sha": git_sha, "variants": kept + entries}
        write_manifest(out, manifest)
        return manifest
    # Unlist what is about to be rebuilt, then list each artifact as soon as it is written: a run
    # killed at any point leaves a manifest whose every entry matches its file.
    save([])
    total = len(specs) * len(chosen)
    report = _rich_progress(total) if progress is True else contextlib.nullcontext(progress or None)
    entries: list[dict] = []
    old, reused = ({e["name"]: e for e in previous} if reuse else {}), []
    code = _code_sha() if reuse else None
    with report as tick, open(out / LOG, "a") as log:
        for spec in specs:
            module, ckpt_sha, ckpt_path = _checkpoint_module(spec, checkpoint)
            job = None
            for v in chosen:
                name = v.name(spec.name)
                if v.precision in MIXED and float_first(spec.name, v.precision) == 0:
                    continue        # no mixed recipe for this model: its file would be the fully quantized one
                if tick:
                    tick("start", name, None)
                key = build_key(v, ckpt_sha, calib, code) if reuse and ckpt_sha else None
                entry = _reusable(out, old.get(name), key)
                if entry is not None:
                    reused.append(name)
                else:
                    job = job or ExportJob(spec, module, calib, calibration_samples(spec, calib))
                    with _quiet(log):
                        log.write(f"== {name}\n")
                        log.flush()
                        data = v.build(job)
                    entry = {**_manifest_entry(spec, v, data, ckpt_sha, calib, ckpt_path), **({"build_key": key} if key else {})}
                    atomic_write(out / entry["path"], data)
                entries.append(entry)
                save(entries)
                if tick:
                    tick("done", name, entry)
    final = save(entries)
    return {**final, "reused": reused} if reuse else final     # "reused": not written to manifest.json



def _spec(m: str | ModelSpec) -> ModelSpec:
    if isinstance(m, ModelSpec):
        return m
    try:
        return get_model(m)
    except KeyError as e:
        raise BadInput(str(e.args[0])) from None


def _checkpoint_module(spec: ModelSpec, checkpoint: str | Path | None):
    ckpt = Path(checkpoint) if checkpoint is not None else spec.weights
    if ckpt is None:
        return spec.build().eval(), None, None
    try:
        module = load_checkpoint_module(ckpt, spec.build)
    except (ValueError, FileNotFoundError) as e:
        raise BadInput(str(e)) from None
    return module.eval(), sha256_file(ckpt), str(Path(ckpt).resolve())


def _manifest_entry(spec: ModelSpec, v: Variant, data: bytes, ckpt_sha: str | None, calib: CalibrationConfig,
                    ckpt_path: str | None = None) -> dict:
    io = lambda ts: [{"name": t.name, "shape": list(t.shape), "dtype": t.dtype} for t in ts]  # noqa: E731
    return {"name": v.name(spec.name), "model": spec.name, "format": v.format, "precision": v.precision,
            "path": v.relpath(spec.name), "sha256": sha256_bytes(data), "bytes": len(data),
            "op_counts": v.op_counts(data), "converter": v.converter_versions(),
            "source_checkpoint_sha256": ckpt_sha, "source_checkpoint": ckpt_path,
            "calibration": calib.record(v.calib_method) if v.calibrated else None,
            "inputs": io(spec.inputs), "outputs": io(spec.outputs)}


def _code_sha() -> str:
    """sha256 over the source of quantization/ and models/ (what the exported bytes are built by)."""
    from models.provenance import source_sha
    return source_sha("quantization", "models")


def build_key(v: Variant, ckpt_sha: str | None, calib: CalibrationConfig, code_sha: str | None) -> str:
    """What an artifact's bytes depend on, hashed (exports are deterministic: the module docstring)."""
    import json
    return sha256_bytes(json.dumps({"variant": v.key, "checkpoint": ckpt_sha, "code": code_sha,
                                    "calibration": calib.record(v.calib_method) if v.calibrated else None,
                                    "converter": v.converter_versions()}, sort_keys=True).encode())


def _reusable(out: Path, entry: dict | None, key: str | None) -> dict | None:
    """The previous entry when it was built from the same inputs and its file is intact."""
    if not key or not entry or entry.get("build_key") != key:
        return None
    path = out / entry["path"]
    return entry if path.is_file() and sha256_file(path) == entry.get("sha256") else None


def _previous_entries(out: Path) -> list[dict]:
    if not (out / MANIFEST).is_file():
        return []
    try:
        return load_manifest(out)["variants"]
    except BadInput:
        return []  # a broken old manifest is replaced, not merged


def _git_sha() -> str | None:
    try:
        r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                           capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return r.stdout.strip() or None if r.returncode == 0 else None


@contextlib.contextmanager
def _quiet(log) -> Iterator[None]:
    """Send fd 1 and 2 (the converters print from C++ and Python alike) to the log file."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    try:
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        os.close(saved[0])
        os.close(saved[1])


@contextlib.contextmanager
def _rich_progress(total: int) -> Iterator[ProgressFn]:
    """A rich bar on the real stderr (duplicated before ``_quiet`` redirects fd 2)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    stream = os.fdopen(os.dup(2), "w")
    console = Console(file=stream, stderr=True)
    with stream, Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                          TimeElapsedColumn(), console=console, transient=False) as bar:
        task = bar.add_task("export", total=total)

        def tick(event: str, name: str, entry: dict | None) -> None:
            if event == "start":
                bar.update(task, description=f"export {name}")
            else:
                bar.advance(task)
                bar.console.print(f"  {name}: {entry['bytes']:,} bytes")
        yield tick
        bar.update(task, description="export done")
