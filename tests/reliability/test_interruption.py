"""Interruption: kill -9 of a quick nightly at random points, and two nightlies at once.

``BLENDBENCH_KILLS`` (default 30) kills at uniform random times over a run,
plus two kills inside each step (a random delay after the step starts; 0-50
ms for the short history write and comparison), each on the same folders.

After every kill the SQLite history passes ``PRAGMA integrity_check``, holds
only complete runs (every run's row count matches its rows) and none of the
runs stored before; every manifest entry matches its file's sha256 (an
artifact is complete or unlisted); no worker outlives the killed nightly; the
next nightly starts and, at the end, one runs to completion and leaves no
temp files. Two nightlies at once: the second refuses with one line (exit 2).
"""
from __future__ import annotations

import hashlib
import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
KILLS = int(os.environ.get("BLENDBENCH_KILLS", "30"))


def nightly_cmd(root: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "harness.cli", "nightly", "--quick", "--models", "blendshapes-tiny",
            "--variants", "onnx.fp32,tflite.fp32", "--backends", "onnxruntime", "litert", "--threads", "1",
            "--out", str(root / "art"), "--reports", str(root / "rep"), "--db", str(root / "rep" / "history.sqlite"),
            *extra]


def _env() -> dict:
    return {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}


def check_state(root: Path) -> dict:
    """Integrity of what a (killed) nightly left: {"runs": ids, "problems": [...]}."""
    problems, runs = [], []
    db = root / "rep" / "history.sqlite"
    if db.is_file():
        con = sqlite3.connect(db)
        try:
            ok = con.execute("PRAGMA integrity_check").fetchone()[0]
            if ok != "ok":
                problems.append(f"integrity_check: {ok}")
            for run_id, n_rows in con.execute("SELECT run_id, n_rows FROM runs"):
                runs.append(run_id)
                got = con.execute("SELECT COUNT(*) FROM rows WHERE run_id=?", (run_id,)).fetchone()[0]
                if got != n_rows:
                    problems.append(f"run {run_id}: {got} rows stored, {n_rows} expected")
        finally:
            con.close()
    manifest = root / "art" / "manifest.json"
    if manifest.is_file():
        m = json.loads(manifest.read_text())          # written atomically: always whole JSON
        for e in m["variants"]:
            f = root / "art" / e["path"]
            if not f.is_file() or hashlib.sha256(f.read_bytes()).hexdigest() != e["sha256"]:
                problems.append(f"{f}: listed but missing or not matching its sha256")
    return {"runs": runs, "problems": problems}


def _workers_in(root: Path) -> list[int]:
    """Worker processes still alive whose job file lies under ``root`` (the nightly's scratch folder)."""
    out = subprocess.run(["ps", "-eo", "pid,args"], capture_output=True, text=True).stdout.splitlines()
    return [int(ln.split()[0]) for ln in out[1:] if "harness.workers.worker" in ln and str(root) in ln]


PHASES = ("export", "validate", "bench", "report", "store", "compare")


class Nightly:
    """A nightly subprocess whose stderr is read as it comes, so a kill can wait for a step to start."""

    def __init__(self, root: Path):
        self.started: dict[str, float] = {}
        self.err: list[str] = []
        self.proc = subprocess.Popen(nightly_cmd(root), cwd=REPO, env=_env(), stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, text=True)
        self.t0 = time.monotonic()
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self):
        for line in self.proc.stderr:
            self.err.append(line)
            if line.strip().startswith("> "):
                self.started.setdefault(line.strip()[2:].split()[0], time.monotonic())

    def kill_at(self, at_s: float | None, phase: str | None, delay_s: float) -> str:
        """SIGKILL at ``at_s`` seconds after start, or ``delay_s`` after ``phase`` began; the step it hit."""
        while self.proc.poll() is None:
            now = time.monotonic()
            if (at_s is not None and now - self.t0 >= at_s) or \
                    (phase is not None and phase in self.started and now - self.started[phase] >= delay_s):
                os.kill(self.proc.pid, signal.SIGKILL)
                break
            time.sleep(0.005)
        rc = self.proc.wait()
        self.reader.join(timeout=5)
        if rc != -signal.SIGKILL:
            return "finished"
        return max(self.started, key=self.started.get) if self.started else "start-up"


@pytest.mark.slow
def test_kill9_at_random_points(tmp_path):
    rng = random.Random(int(os.environ.get("BLENDBENCH_KILL_SEED", "8")))
    root = tmp_path
    first = subprocess.run(nightly_cmd(root), cwd=REPO, env=_env(), capture_output=True, text=True, timeout=600)
    assert "failed steps" not in first.stdout, first.stdout + first.stderr[-2000:]
    span = 40.0
    stored: set[str] = set(check_state(root)["runs"])
    plan = [("random", rng.uniform(0.5, span), None, 0.0) for _ in range(KILLS)]
    plan += [("in-step", None, ph, rng.uniform(0.0, 0.05 if ph in ("store", "compare") else 2.0))
             for ph in PHASES for _ in range(2)]
    rng.shuffle(plan)
    phases: dict[str, int] = {}
    log = []
    for i, (mode, at, phase, delay) in enumerate(plan):
        hit = Nightly(root).kill_at(at, phase, delay)
        phases[hit] = phases.get(hit, 0) + 1
        time.sleep(0.5)
        assert not _workers_in(root), f"kill {i}: workers outlived the nightly"
        state = check_state(root)
        assert not state["problems"], (i, mode, at, phase, hit, state["problems"])
        assert stored <= set(state["runs"]), f"kill {i} ({mode}, {hit}): stored runs lost"
        stored = set(state["runs"])
        log.append({"kill": i, "mode": mode, "at_s": at, "phase": phase, "delay_s": delay, "hit": hit,
                    "runs": len(stored)})
    last = subprocess.run(nightly_cmd(root), cwd=REPO, env=_env(), capture_output=True, text=True, timeout=600)
    assert "failed steps" not in last.stdout and "nightly " in last.stdout, last.stdout + last.stderr[-2000:]
    leftovers = [p for p in root.rglob("*") if ".tmp" in p.name or p.name == ".nightly-tmp"]
    assert not leftovers, leftovers
    state = check_state(root)
    assert not state["problems"] and stored < set(state["runs"])
    summary = {"kills": len(plan), "random_kills": KILLS, "in_step_kills": len(plan) - KILLS,
               "killed_during": phases, "runs_stored": len(state["runs"]), "problems": 0,
               "history_runs_lost": 0, "log": log}
    out = Path(os.environ.get("BLENDBENCH_KILL_REPORT", tmp_path / "kills.json"))
    out.write_text(json.dumps(summary, indent=1))
    print(json.dumps({k: v for k, v in summary.items() if k != "log"}))


def test_two_nightlies_at_once_the_second_refuses(tmp_path):
    a = subprocess.Popen(nightly_cmd(tmp_path), cwd=REPO, env=_env(), stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    lock = tmp_path / "rep" / "history.sqlite.lock"
    try:
        deadline = time.monotonic() + 60
        while not (lock.is_file() and lock.read_text().startswith("pid")):
            assert time.monotonic() < deadline and a.poll() is None, "first nightly never took the lock"
            time.sleep(0.1)
        b = subprocess.run(nightly_cmd(tmp_path, "--lock-wait", "1"), cwd=REPO, env=_env(), capture_output=True,
                           text=True, timeout=120)
        err = b.stderr.strip().splitlines()
        assert b.returncode == 2 and "Traceback" not in b.stderr
        assert len(err) == 1 and err[0].startswith("error: ") and "another nightly holds the history lock" in err[0]
        assert f"pid {a.pid}" in err[0]
    finally:
        a.kill()
        a.communicate()
    assert not check_state(tmp_path)["problems"]
