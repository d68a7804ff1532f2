"""Bench jobs on a real local Ray cluster (a head and two device hosts on 127.0.0.1) into a real
PostgreSQL history; a device host killed mid-run; two nightlies at once against one database.

One cluster for the module (Ray takes seconds to start), small object stores, the tiny blendshape
model, one variant, one backend, one thread count; every wait is bounded.
"""
from __future__ import annotations

import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from harness.cluster.nodes import head_argv, join_argv
from harness.history.store import History

REPO = Path(__file__).resolve().parents[1]
DEVICES = ("lab-x86-a", "lab-x86-b")
NIGHTLY = ["--quick", "--models", "blendshapes-tiny", "--variants", "onnx.fp32", "--backends", "onnxruntime",
           "--threads", "1"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LocalCluster:
    def __init__(self, root: Path):
        self.root, self.procs = root, {}
        token = root / "token"
        token.write_text(secrets.token_hex(32))
        self.env = {**os.environ, "PYTHONPATH": str(REPO), "RAY_AUTH_TOKEN_PATH": str(token),
                    "RAY_USAGE_STATS_ENABLED": "0", "RAY_health_check_period_ms": "1000",
                    "RAY_health_check_timeout_ms": "1000", "RAY_health_check_failure_threshold": "5"}
        self.port, client = _free_port(), _free_port()
        self.address = f"ray://127.0.0.1:{client}"
        self._start("head", head_argv("127.0.0.1", self.port, client, 80, str(root / "ray")))
        self._started("head")

    def _started(self, name: str, timeout: float = 120.0) -> None:
        """Wait until the node's `ray start` says it runs (a node joining a head still starting times out)."""
        deadline, log = time.monotonic() + timeout, self.root / f"{name}.log"
        while "Ray runtime started" not in log.read_text(errors="replace"):
            assert self.procs[name].poll() is None and time.monotonic() < deadline, log.read_text()[-3000:]
            time.sleep(0.3)

    def _start(self, name: str, argv: list[str], **env) -> None:
        log = open(self.root / f"{name}.log", "wb")
        self.procs[name] = subprocess.Popen(argv, env={**self.env, **env}, stdout=log, stderr=log,
                                            stdin=subprocess.DEVNULL, start_new_session=True, cwd=REPO)

    def join(self, device: str) -> None:
        self._start(device, join_argv(f"127.0.0.1:{self.port}", device, host="127.0.0.1", object_store_mb=80),
                    BLENDBENCH_ARTIFACT_CACHE=str(self.root / f"cache-{device}"))
        self._started(device)

    def kill(self, name: str) -> None:
        """SIGKILL the node's whole process group: raylet, its workers, their bench subprocesses."""
        p = self.procs.pop(name)
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.wait(timeout=30)

    def devices(self) -> set[str]:
        p = subprocess.run([sys.executable, "-m", "harness.cli", "cluster", "status", self.address], env=self.env,
                           capture_output=True, text=True, timeout=240, cwd=REPO)   # connect() may ask 4 times
        return {ln.split(":")[0] for ln in p.stdout.splitlines() if ": " in ln} if p.returncode == 0 else set()

    def wait_for(self, devices, timeout: float = 300.0) -> None:
        deadline = time.monotonic() + timeout
        while not set(devices) <= self.devices():
            dead = [n for n, p in self.procs.items() if p.poll() is not None]
            assert not dead and time.monotonic() < deadline, \
                f"cluster not up: dead {dead}; " + (self.root / "head.log").read_text()[-2000:]
            time.sleep(1.0)

    def nightly(self, db: str, root: Path, *extra: str, cluster: bool = True, **popen):
        argv = [sys.executable, "-m", "harness.cli", "nightly", *NIGHTLY, "--db", db, "--out", str(root / "art"),
                "--reports", str(root / "rep"), *(["--cluster", self.address] if cluster else []), *extra]
        return subprocess.Popen(argv, env=self.env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, **popen)

    def client_server_logs(self) -> str:
        """The tails of the head's Ray Client server logs (why a driver could not connect)."""
        logs = sorted((self.root / "ray").glob("session_*/logs/ray_client_server*.err"))
        return "".join(f"\n--- {p.name}:\n{p.read_text(errors='replace')[-1500:]}" for p in logs[-3:])

    def stop(self) -> None:
        for name in [n for n in self.procs if n != "head"] + ["head"]:
            if name in self.procs:
                self.kill(name)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    try:
        import ray  # noqa: F401
    except ImportError:
        from pg_server import unavailable
        unavailable("the ray package is not installed")
    c = LocalCluster(tmp_path_factory.mktemp("ray"))
    try:
        for d in DEVICES:
            c.join(d)
        c.wait_for(DEVICES)
        yield c
    finally:
        c.stop()


def _finish(p, timeout=600):
    out, err = p.communicate(timeout=timeout)
    return p.returncode, out, err


def test_one_cluster_nightly_writes_both_devices_into_one_postgres_history(cluster, pg_url, tmp_path):
    for i in range(2):            # the second run is compared per device with the first
        rc, out, err = _finish(cluster.nightly(pg_url, tmp_path))
        assert rc == 0, out + err[-3000:] + cluster.client_server_logs()
    rep = json.loads((tmp_path / "rep" / "latest" / "report.json").read_text())
    assert sorted(rep["devices"]) == list(DEVICES) and rep["cluster"]["artifacts_shipped"] == 1
    assert {r["device"] for r in rep["rows"]} == set(DEVICES) and all(r["status"] == "ok" for r in rep["rows"])
    cmp_ = rep["comparison"]
    assert set(cmp_["per_device"]) == set(DEVICES)
    assert all(len(c["baseline_runs"]) == 1 for c in cmp_["per_device"].values())
    assert {f["device"] for f in cmp_["findings"]} == set(DEVICES)
    assert {e["device"] for e in rep["budget"]} == set(DEVICES)
    with History(pg_url) as h:
        assert h.devices() == list(DEVICES) and h.integrity() == "ok"
        run = h.runs()[0]
        assert run["devices"] == list(DEVICES) and run["n_rows"] == 2 and run["n_lost"] == 0
    p = subprocess.run([sys.executable, "-m", "harness.cli", "history", "--db", pg_url], env=cluster.env, cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and all(p.stdout.count(d) >= 2 for d in DEVICES), p.stdout + p.stderr
    cached = list((cluster.root / "cache-lab-x86-a").glob("*.onnx"))
    assert len(cached) == 1 and cached[0].name.startswith(rep["artifacts"][0]["sha256"])


def test_a_device_host_killed_mid_run_leaves_its_rows_lost(cluster, pg_url, tmp_path):
    victim = "mobile-60fps"
    cluster.join(victim)
    cluster.wait_for([*DEVICES, victim])
    p = cluster.nightly(pg_url, tmp_path, "--devices", "lab-x86-a", victim)
    cache = cluster.root / f"cache-{victim}"
    deadline = time.monotonic() + 300
    while not list(cache.glob("*.onnx")):          # its job has fetched the artifact: it is running
        assert p.poll() is None and time.monotonic() < deadline, p.communicate()
        time.sleep(0.05)
    cluster.kill(victim)
    rc, out, err = _finish(p)
    assert rc == 3 and "failed steps: bench" in out, out + err[-3000:] + cluster.client_server_logs()     # lost rows: a gate failure
    rep = json.loads((tmp_path / "rep" / "latest" / "report.json").read_text())
    by = {r["device"]: r for r in rep["rows"]}
    assert by["lab-x86-a"]["status"] == "ok" and by["lab-x86-a"]["p50_ms"] > 0
    assert by[victim]["status"] == "lost" and by[victim]["reason"].startswith("lost: ")
    assert victim in by[victim]["reason"]
    with History(pg_url) as h:
        assert h.integrity() == "ok"
        run = h.runs()[0]
        assert run["n_rows"] == 2 and run["n_ok"] == 1 and run["n_lost"] == 1
        rows = {r["device"]: r for r in h.run_rows(run["run_id"])}
        assert rows[victim]["status"] == "lost" and rows[victim]["p50_ms"] is None
        assert rows["lab-x86-a"]["repeat_p50_ms"]
    cluster.wait_for(DEVICES)                      # the other hosts are still in the cluster


def test_two_nightlies_at_once_against_one_postgres_history(cluster, pg_url, tmp_path):
    """Shells started at once against one database, no cluster: two devices run side by side, a second
    nightly of the same device waits for the first (its advisory lock); all complete, nothing lost or mixed."""
    runs = {"a1": "lab-x86-a", "b": "lab-x86-b", "a2": "lab-x86-a"}
    procs = {k: cluster.nightly(pg_url, tmp_path / k, "--device", d, "--lock-wait", "600", cluster=False)
             for k, d in runs.items()}
    for k, p in procs.items():
        rc, out, err = _finish(p)
        assert rc == 0, f"{k}: {out}{err[-3000:]}"
    with History(pg_url) as h:
        assert h.integrity() == "ok"
        stored = h.runs()
        assert len(stored) == 3 and sorted(r["device"] for r in stored) == ["lab-x86-a", "lab-x86-a", "lab-x86-b"]
        for r in stored:
            rows = h.run_rows(r["run_id"])
            assert len(rows) == r["n_rows"] == 1            # blendshapes-tiny.onnx.fp32 on onnxruntime, 1 thread
            assert {x["device"] for x in rows} == {r["device"]}
            rep = json.loads(Path(r["report_path"]).read_text())
            assert [x["variant"] for x in rep["rows"]] == [x["variant"] for x in rows]
            assert rows[0]["repeat_p50_ms"] == pytest.approx(rep["rows"][0]["repeat_p50_ms"])
        first, second = sorted((r for r in stored if r["device"] == "lab-x86-a"), key=lambda r: r["created"])
        assert second["created"] > first["stored"]          # the same device: one after the other


def test_connect_asks_again_when_the_head_cannot_start_a_client_server(monkeypatch, capsys):
    """Ray Client's "Initialization failure from server" (the head's proxy did not get this driver's server
    process up in time) is retried; other errors are not; the message carries the traceback's last line."""
    import ray
    from harness.cluster import jobs as cl
    from models.errors import BadInput

    calls = []

    def init(**kw):
        calls.append(kw["address"])
        if len(calls) == 1:
            raise ConnectionAbortedError("Initialization failure from server:\nTraceback ...\n"
                                         "RuntimeError: Starting Ray client server failed.")

    monkeypatch.setattr(cl, "CONNECT_BACKOFF_S", 0.0)
    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", init)
    cl.connect("ray://h:1")
    assert calls == ["ray://h:1"] * 2 and "Starting Ray client server failed" in capsys.readouterr().out

    def refused(**kw):
        calls.append(kw["address"])
        raise ConnectionError("ray client connection timeout")

    calls.clear()
    monkeypatch.setattr(ray, "init", refused)
    with pytest.raises(BadInput, match=r"cannot connect to the Ray cluster \(ray client connection timeout\)"):
        cl.connect("ray://h:1")
    assert len(calls) == 1
