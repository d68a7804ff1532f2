"""Bench jobs fanned out to device hosts with Ray (``blendbench nightly --cluster ADDRESS``).

A device host is a Ray worker node that owns one device: it carries the custom
resource ``device:<profile>`` = 1 (``blendbench cluster join``; ``<profile>`` is a
profile of ``harness/timing/devices.toml``). The nightly exports once where it runs, puts
each artifact into the object store ONCE (keyed by its sha256) and submits one job
per (device, variant, backend, threads); a job asks for the device's whole resource,
so no two timing jobs ever run on one device at once, and Ray places it on the node
that owns the device. A job first looks for the artifact in the host's cache by
content hash and fetches the bytes only when they are not there (checked against the
hash), then runs :func:`harness.timing.bench.run_bench` for that one configuration on the
host (the same subprocess workers, timeouts and accuracy rows as a local bench) and
returns whole rows named with the device.

The driver collects rows; it never writes them half: a job whose host dies (the
node leaves the cluster, its worker crashes) or that gives no result in time becomes
rows with status ``"lost"`` and the reason, and the other devices' jobs go on. The
nightly stores the whole run in one transaction afterwards.

Interleaving: on one device the jobs run one after another in submission order
(round-robin over the configurations), but the repeats of one configuration run back
to back inside its job, so a cluster run's per-pass common-mode factors are coarser
than a local run's.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import socket
import tempfile
import time
from pathlib import Path
from typing import Sequence

from models.errors import BadInput

from quantization.manifest import sha256_file

RESOURCE_PREFIX = "device:"
CACHE_ENV = "BLENDBENCH_ARTIFACT_CACHE"
POLL_S = 1.0
CONNECT_ATTEMPTS = 4
CONNECT_BACKOFF_S = 3.0


def device_resource(device: str) -> str:
    return RESOURCE_PREFIX + device


def connect(address: str) -> None:
    """Join the cluster at ``address`` as a driver: ``ray://HEAD:CLIENT_PORT`` (Ray Client, from any
    machine), ``HEAD:PORT`` or ``auto`` (this machine is a node of the cluster)."""
    try:
        import ray
    except ImportError:
        raise BadInput("--cluster needs the ray package (pip install 'ray[client]')") from None
    if ray.is_initialized():
        return
    for attempt in range(1, CONNECT_ATTEMPTS + 1):
        try:
            ray.init(address=address, namespace="blendbench", log_to_driver=False, logging_level="ERROR")
            return
        except ConnectionAbortedError as e:
            # the head's Ray Client proxy could not start this driver's server process in time: a loaded head, or
            # a start that hangs (seen on a quiet 2-core host: the server's log stays empty, and the next start
            # answers in a second); the client disconnected cleanly, so asking again is safe
            why = _reason(e)
            if attempt < CONNECT_ATTEMPTS:
                print(f"cluster: {address}: the head did not start a client server ({why}); retrying", flush=True)
                time.sleep(CONNECT_BACKOFF_S * attempt)
        except Exception as e:  # ray raises ConnectionError, RuntimeError, grpc errors ...
            why = _reason(e)
            break
    raise BadInput(f"--cluster {address}: cannot connect to the Ray cluster ({why})") from None


def _reason(e: BaseException) -> str:
    """The informative line of a Ray connection error: Ray Client puts the server's whole traceback after a
    headline ("Initialization failure from server:"), whose last line says what failed."""
    lines = [ln.strip() for ln in str(e).strip().splitlines() if ln.strip()]
    if not lines:
        return type(e).__name__
    return (lines[0] if len(lines) == 1 else f"{lines[0].rstrip(':')}: {lines[-1]}")[:300]


def disconnect() -> None:
    import ray
    if ray.is_initialized():
        ray.shutdown()


def cluster_devices() -> dict[str, list[dict]]:
    """{device: [alive node {"node_id", "host", "address"}]} of the connected cluster."""
    import ray
    out: dict[str, list[dict]] = {}
    for n in ray.nodes():
        if not n.get("Alive"):
            continue
        for res in n.get("Resources", {}):
            if res.startswith(RESOURCE_PREFIX):
                out.setdefault(res[len(RESOURCE_PREFIX):], []).append(
                    {"node_id": n["NodeID"], "host": n.get("NodeManagerHostname"), "address": n.get("NodeManagerAddress")})
    return out


def pick_devices(wanted: Sequence[str] | None) -> list[str]:
    """The devices to bench: ``wanted`` (each must have a live host) or every device in the cluster."""
    have = cluster_devices()
    if not have:
        raise BadInput("--cluster: no device host in the cluster (start one with `blendbench cluster join`)")
    if not wanted:
        return sorted(have)
    missing = [d for d in wanted if d not in have]
    if missing:
        raise BadInput(f"--devices: no live host for {', '.join(missing)}; the cluster has {', '.join(sorted(have))}")
    return list(dict.fromkeys(wanted))


# ------------------------------------------------------------------ device-host side
def artifact_cache_dir() -> Path:
    return Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "blendbench" / "artifacts")


def cached_artifact(sha: str, suffix: str, blob_ref) -> Path:
    """The artifact of content hash ``sha`` in this host's cache, fetched from the object store when absent."""
    root = artifact_cache_dir()
    root.mkdir(parents=True, exist_ok=True)
    path = root / f"{sha}{suffix}"
    if path.is_file() and sha256_file(path) == sha:
        return path
    import ray
    data = ray.get(blob_ref)
    if hashlib.sha256(data).hexdigest() != sha:
        raise RuntimeError(f"artifact {sha[:12]}: the bytes received do not match their sha256")
    fd, tmp = tempfile.mkstemp(dir=root, prefix=f".{sha[:12]}.", suffix=".tmp")
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)
    return path


def run_job(job: dict, blobs: dict) -> dict:
    """One (device, variant, backend, threads) bench job on the host that owns the device (a Ray task).
    ``blobs``: {sha256: ObjectRef of the artifact bytes}; only the missing ones are fetched."""
    from harness.timing.bench import machine_info, run_bench

    entry = dict(job["entry"])
    root = Path(tempfile.mkdtemp(prefix="bb-job-"))
    try:
        for key, sha in (("path", entry["sha256"]), ("reference", (entry.get("reference") or {}).get("sha256"))):
            if key == "reference" and not (sha and (entry.get("reference") or {}).get("path")):
                continue
            rel = entry["path"] if key == "path" else entry["reference"]["path"]
            src = cached_artifact(sha, Path(rel).suffix, blobs[sha])
            dst = root / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dst)
        (root / "manifest.json").write_text(json.dumps({**job["manifest_head"], "variants": [entry]}))
        res = run_bench(root, backends=[job["backend"]], threads=(job["threads"],), quick=job["quick"],
                        repeats=job["repeats"], progress=False, **job.get("bench_kw", {}))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    rows = [r for r in res["rows"] if r["variant"] == job["variant"] and r["backend"] == job["backend_name"]]
    host = socket.gethostname()
    for r in rows:
        r.update(device=job["device"], host=host)
    return {"rows": rows, "machine": {**machine_info(), "host": host}, "versions": res.get("versions", {}),
            "overhead": res.get("overhead", {}).get("rows", [])}


# ------------------------------------------------------------------ driver side
def lost_row(job: dict, reason: str) -> dict:
    from harness.timing.rows import ROW_KEYS
    r = dict.fromkeys(ROW_KEYS)
    e = job["entry"]
    r.update(model=e["model"], variant=job["variant"], format="torch" if job["backend_name"] == "torch" else e["format"],
             precision="fp32" if job["backend_name"] == "torch" else e["precision"], backend=job["backend_name"],
             threads=job["threads"], status="lost", reason=f"lost: {reason}", device=job["device"])
    return r


def plan_jobs(artifact_dir: Path, devices: Sequence[str], backends: Sequence[str] | None, threads: Sequence[int],
              quick: bool, repeats: int | None, bench_kw: dict | None = None) -> tuple[list[dict], dict]:
    """The jobs, round-robin over devices, and the artifacts to ship {sha256: path}."""
    from harness.backends import BACKENDS, backend_ref, backends_for, resolve_backend
    from quantization.manifest import load_manifest

    manifest = load_manifest(artifact_dir)
    try:
        selected = [resolve_backend(b) for b in backends] if backends else list(BACKENDS.values())
    except (KeyError, ImportError, AttributeError) as e:
        raise BadInput(f"--backends: {e.args[0] if e.args else e}") from None
    head = {k: v for k, v in manifest.items() if k != "variants"}
    files: dict[str, Path] = {}
    configs = []
    torch_done = set()
    for e in manifest["variants"]:
        files[e["sha256"]] = artifact_dir / e["path"]
        ref = e.get("reference") or {}
        if isinstance(ref, dict) and ref.get("path"):      # an imported file's reference travels with it
            ref = {**ref, "sha256": ref.get("sha256") or sha256_file(artifact_dir / ref["path"])}
            e = {**e, "reference": ref}
            files[ref["sha256"]] = artifact_dir / ref["path"]
        for cls in backends_for(e["format"], selected):
            configs.append((e, cls, e["name"]))
        if BACKENDS["torch"] in selected and e["model"] not in torch_done:
            torch_done.add(e["model"])
            configs.append((e, BACKENDS["torch"], f"{e['model']}.torch.fp32"))
    jobs = []
    for e, cls, variant in configs:
        for t in threads:
            for d in devices:
                jobs.append({"device": d, "entry": e, "manifest_head": head, "variant": variant,
                             "backend": backend_ref(cls), "backend_name": cls.name, "threads": int(t),
                             "quick": quick, "repeats": repeats, "bench_kw": bench_kw or {}})
    return jobs, files


def _lose_stalled(pending: dict, last_progress: dict, job_timeout: float, lose) -> None:
    """Pending jobs whose device left the cluster, or finished no job for ``job_timeout`` s, are lost."""
    alive = cluster_devices()
    now = time.monotonic()
    for ref, job in list(pending.items()):
        d = job["device"]
        if d not in alive:
            lose(ref, f"the host of device {d} left the cluster (node died or was stopped) before this job "
                      f"finished")
        elif now - last_progress[d] > job_timeout:
            lose(ref, f"device {d} finished no job in {job_timeout:g} s")


def bench_on_cluster(artifact_dir: str | Path, devices: Sequence[str], backends: Sequence[str] | None = None,
                     threads: Sequence[int] = (1, 2), quick: bool = False, repeats: int | None = None,
                     job_timeout: float | None = None, progress=print, bench_kw: dict | None = None) -> dict:
    """Run every job on its device's host; the result has ``run_bench``'s shape (rows named with their device)
    plus ``"cluster": {"devices": {device: {"host", "node_id", "jobs", "lost"}}}``.
    ``job_timeout``: seconds a device may go without finishing a job before its remaining jobs are lost."""
    import ray

    artifact_dir = Path(artifact_dir)
    jobs, files = plan_jobs(artifact_dir, devices, backends, threads, quick, repeats, bench_kw)
    job_timeout = job_timeout or (300.0 if quick else 1800.0)
    blobs = {sha: ray.put(path.read_bytes()) for sha, path in files.items()}     # each artifact once
    task = ray.remote(run_job)
    pending = {}
    for job in jobs:
        ref = task.options(num_cpus=0, max_retries=0, resources={device_resource(job["device"]): 1},
                           name=f"bench {job['device']} {job['variant']} {job['backend_name']} t={job['threads']}"
                           ).remote(job, blobs)
        pending[ref] = job
    rows_by_job: dict[int, list[dict]] = {}
    info = {d: {"host": None, "node_id": None, "jobs": 0, "lost": 0, "machine": None} for d in devices}
    versions: dict = {}
    overhead: list = []
    last_progress = {d: time.monotonic() for d in devices}
    done = 0

    def lose(ref, reason: str) -> None:
        job = pending.pop(ref)
        rows_by_job[id(job)] = [lost_row(job, reason)]
        info[job["device"]]["lost"] += 1
        with contextlib.suppress(Exception):    # cancelling a task of a dead node can fail; it is lost anyway
            ray.cancel(ref, force=True)

    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1, timeout=POLL_S)
        for ref in ready:
            job = pending[ref]
            d = job["device"]
            try:
                res = ray.get(ref)
            except ray.exceptions.RayTaskError as e:     # the job ran and raised: its rows failed, not lost
                pending.pop(ref)
                why = (str(e.cause if e.cause is not None else e).strip().splitlines() or [""])[-1][:300]
                rows_by_job[id(job)] = [{**lost_row(job, ""), "status": "failed",
                                         "reason": f"job failed on the host of device {d}: {why}"}]
                continue
            except Exception as e:  # the node died, its worker crashed, the object was lost
                lose(ref, f"{type(e).__name__} on the host of device {d}: "
                          f"{(str(e).strip().splitlines() or [''])[-1][:300]}")
                continue
            pending.pop(ref)
            rows_by_job[id(job)] = res["rows"]
            versions.update(res.get("versions") or {})
            overhead += [{**o, "device": d} for o in res.get("overhead") or []]
            info[d].update(host=res["machine"].get("host"), machine=res["machine"], jobs=info[d]["jobs"] + 1)
            last_progress[d] = time.monotonic()
            done += 1
            if progress:
                r = (res["rows"] or [{}])[0]
                p50 = r.get("p50_ms")
                progress(f"[{done}/{len(jobs)}] {d}: {job['variant']} {job['backend_name']} t={job['threads']} "
                         f"{r.get('status', '?')}" + (f" p50 {p50:.3f} ms" if p50 else ""))
        if not pending:
            break
        _lose_stalled(pending, last_progress, job_timeout, lose)
    rows = [r for job in jobs for r in rows_by_job.get(id(job), [])]
    for d, nodes in cluster_devices().items():
        if d in info and nodes:
            info[d]["node_id"] = nodes[0]["node_id"]
    return {"rows": rows, "machine": {"cluster": {d: i["machine"] for d, i in info.items()}},
            "versions": versions,
            "overhead": {"median_pct": None, "rows": overhead},
            "protocol": {"cluster": True, "threads": [int(t) for t in threads], "quick": quick, "repeats": repeats,
                         "job_timeout_s": job_timeout},
            "cluster": {"devices": {d: {k: v for k, v in i.items() if k != "machine"} for d, i in info.items()},
                        "artifacts_shipped": len(blobs), "jobs": len(jobs)}}
