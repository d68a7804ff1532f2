"""Reports from synthetic rows: report.json/md/html, embedded PNGs, latest, re-render, Chromium render."""
from __future__ import annotations

import base64
import io
import json
import re
import shutil
import subprocess

import numpy as np
import pytest

from harness.timing.budget import DeviceProfile, budget_entries
from harness.cli import main
from harness.report.plots import pareto_front
from harness.report.write import build_report, load_report, resolve_run, write_report
from models.errors import BadInput

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def synthetic_bench(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    rows = []
    specs = [("onnx", "fp32", 0.0, 1.0), ("onnx", "int8-dynamic", 0.2, 0.6), ("tflite", "fp32", 0.0, 1.1),
             ("torch", "fp32", 0.0, 2.0)]
    for fmt, prec, dmne, speed in specs:
        backends = {"onnx": ["onnxruntime"], "tflite": ["litert", "tflite-runtime"], "torch": ["torch"]}[fmt]
        for b in backends:
            for t in (1, 2):
                variant = f"blendshapes.{fmt}.{prec}"
                r = {"model": "blendshapes", "variant": variant, "format": fmt, "precision": prec, "backend": b,
                     "threads": t, "status": "ok", "reason": "", "bytes": int(2e6 * (0.3 if "int8" in prec else 1))}
                if b == "tflite-runtime":
                    r.update(status="skipped", reason="skipped: tflite-runtime side venv not set up")
                elif fmt == "tflite" and t == 2:
                    r.update(status="failed", reason="worker crashed: signal 11 (SIGSEGV)")
                else:
                    p50 = speed * (0.7 if t == 2 else 1.0) * (1 + 0.05 * rng.random())
                    reps = list(p50 * (1 + 0.02 * rng.standard_normal(3)))
                    r.update(p50_ms=p50, p90_ms=p50 * 1.1, p99_ms=p50 * 1.4, mean_ms=p50 * 1.02, std_ms=0.05,
                             min_ms=p50 * 0.9, n_runs=60, peak_rss_mb=120.0, mne_avg=4.0 + dmne,
                             mne_avg_noisy=5.0 + dmne, dmne=dmne, dmne_noisy=dmne, gflops=None,
                             repeat_p50_ms=reps)
                rows.append(r)
    return {"rows": rows, "machine": {"cpu": "synthetic", "cores_logical": 2}, "versions": {"onnxruntime": "1.0"},
            "overhead": {"median_pct": 0.8, "rows": [{"variant": "blendshapes.onnx.fp32", "backend": "onnxruntime",
                                                      "threads": 1, "p50_ms": 1.0, "bare_p50_ms": 0.99,
                                                      "overhead_pct": 1.0}]}}


def synthetic_report(run_id: str = "20250101T000000Z-0001", seed: int = 0) -> dict:
    bench = synthetic_bench(seed)
    budget = budget_entries(bench["rows"], DeviceProfile("this-machine", 33.3, 30.0), {"blendshapes": 0.05})
    steps = [{"name": "bench", "status": "ok", "seconds": 1.0}]
    peak = {"fp32_gflops": {"1": 100.0, "2": 180.0}, "int8_gops": {"1": 400.0, "2": 700.0}, "n": 512,
            "bandwidth_gbs": {"1": 20.0, "2": 25.0}, "int8_kernel": "torch._int_mm"}
    return build_report(bench, run_id=run_id, budget=budget, steps=steps, mode="quick",
                        roofline={"peak": peak, "costs": {}})


def _embedded_pngs(html: str) -> list[bytes]:
    return [base64.b64decode(m) for m in re.findall(r"src='data:image/png;base64,([A-Za-z0-9+/=]+)'", html)]


def test_report_files_from_synthetic_rows(tmp_path):
    rep = synthetic_report()
    run_dir = write_report(rep, tmp_path)
    assert run_dir == tmp_path / rep["run_id"]
    for name in ("report.json", "report.md", "report.html"):
        assert (run_dir / name).is_file()
    stored = json.loads((run_dir / "report.json").read_text())
    assert len(stored["rows"]) == len(rep["rows"]) and stored["budget"] and stored["git_sha"] is not None
    assert stored["perf"]["fp32"]["this-machine"]["onnxruntime"]["blendshapes.onnx.fp32@1t"]["p50_ms"] > 0
    assert resolve_run("latest", tmp_path) == run_dir.resolve()

    md = (run_dir / "report.md").read_text()
    assert "## Failed, fallback, unsupported, skipped and lost rows" in md
    assert "1 row failed: 1 × worker crashed: signal 11 (SIGSEGV)" in md
    assert "2 rows skipped" in md and "tflite-runtime side venv not set up" in md
    assert "## Frame budget (this-machine)" in md and "PASS" in md

    html = (run_dir / "report.html").read_text()
    assert "<script" not in html and "http://" not in html and "https://" not in html   # self-contained
    pngs = _embedded_pngs(html)
    assert len(pngs) == 4
    import matplotlib.image

    for png in pngs:
        assert png.startswith(PNG_MAGIC)
        img = matplotlib.image.imread(io.BytesIO(png), format="png")
        assert img.shape[0] > 100 and img.shape[1] > 100
        assert img[..., :3].std() > 0.05          # not a blank canvas


def test_rerender_from_report_json_only(tmp_path, capsys):
    run_dir = write_report(synthetic_report(), tmp_path)
    for name in ("report.md", "report.html"):
        (run_dir / name).unlink()
    shutil.rmtree(run_dir / "plots")
    assert main(["report", "latest", "--reports", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "1 row failed" in out and str(run_dir / "report.html") in out
    assert len(_embedded_pngs((run_dir / "report.html").read_text())) == 4
    assert (run_dir / "plots" / "latency.png").read_bytes().startswith(PNG_MAGIC)
    assert main(["report", str(run_dir)]) == 0


def test_latest_points_at_newest_and_errors_are_clear(tmp_path, capsys):
    with pytest.raises(BadInput, match="no latest run"):
        resolve_run("latest", tmp_path)
    write_report(synthetic_report("20250101T000000Z-0001"), tmp_path)
    second = write_report(synthetic_report("20250102T000000Z-0002", seed=1), tmp_path)
    assert resolve_run("latest", tmp_path) == second.resolve()
    assert resolve_run("20250101T000000Z-0001", tmp_path).name == "20250101T000000Z-0001"
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "report.json").write_text("{not json")
    assert main(["report", str(tmp_path / "broken")]) == 2
    assert "not valid JSON" in capsys.readouterr().err


def test_report_without_ok_rows_still_renders(tmp_path):
    rows = [{"model": "blendshapes", "variant": "blendshapes.onnx.fp32", "format": "onnx", "precision": "fp32",
             "backend": "onnxruntime", "threads": 1, "status": "failed", "reason": "timeout after 60 s"}]
    rep = build_report({"rows": rows}, run_id="20250101T000000Z-dead",
                       steps=[{"name": "export", "status": "failed", "seconds": 0.1, "error": "BadInput: x"}])
    run_dir = write_report(rep, tmp_path)
    html = (run_dir / "report.html").read_text()
    assert "no data for this plot" in html and "timeout after 60 s" in html and "BadInput: x" in html
    assert load_report(run_dir)["machine"]["cores_logical"] >= 1   # machine info even without a bench block


def test_pareto_front():
    pts = [(1.0, 5.0), (2.0, 4.0), (3.0, 4.5), (0.5, 6.0), (4.0, 3.0)]
    assert pareto_front(pts) == [(0.5, 6.0), (1.0, 5.0), (2.0, 4.0), (4.0, 3.0)]


CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run"]
CHECK_JS = """<script>window.addEventListener('load', () => {
  const imgs = [...document.images];
  const ok = imgs.filter(i => i.complete && i.naturalWidth > 100 && i.naturalHeight > 100).length;
  const p = document.createElement('pre'); p.id = 'img-check';
  p.textContent = 'IMGCHECK ' + ok + '/' + imgs.length; document.body.appendChild(p);
});</script>"""


def _chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.skip("headless Chromium not installed (apt-get install chromium; scripts/install.sh does it)")
    return exe


def test_html_renders_its_plots_and_first_screen_in_headless_chromium(tmp_path):
    exe = _chromium()
    run_dir = write_report(synthetic_report(), tmp_path / "reports")
    # a copy with a checker appended: the browser itself must decode every embedded PNG
    probe = tmp_path / "probe.html"
    probe.write_text((run_dir / "report.html").read_text().replace("</body>", CHECK_JS + "</body>"))
    prof = tmp_path / "profile"
    dom = subprocess.run([exe, *CHROMIUM_FLAGS, f"--user-data-dir={prof}", "--virtual-time-budget=5000",
                          "--dump-dom", probe.as_uri()], capture_output=True, text=True, timeout=90)
    assert "IMGCHECK 4/4" in dom.stdout, dom.stderr[-2000:]
    import matplotlib.image

    # the first screen, as a reader opens the page: the verdict cell's colour in the top 900 px
    shot = tmp_path / "first.png"
    subprocess.run([exe, *CHROMIUM_FLAGS, f"--user-data-dir={prof}", f"--screenshot={shot}",
                    "--window-size=1280,900", "--hide-scrollbars", (run_dir / "report.html").as_uri()],
                   capture_output=True, text=True, timeout=90)
    img = matplotlib.image.imread(str(shot))[..., :3]
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    fail_bg = (abs(r - 0xfd / 255) < 0.03) & (abs(g - 0xdd / 255) < 0.03) & (abs(b - 0xdd / 255) < 0.03)
    assert fail_bg.sum() > 500, "the first screen shows no FAIL verdict cell"
    shot = tmp_path / "shot.png"
    subprocess.run([exe, *CHROMIUM_FLAGS, f"--user-data-dir={prof}", f"--screenshot={shot}",
                    "--window-size=1280,2400", "--hide-scrollbars", (run_dir / "report.html").as_uri()],
                   capture_output=True, text=True, timeout=90)
    img = matplotlib.image.imread(str(shot))[..., :3]
    colored = (img.max(axis=2) - img.min(axis=2)) > 0.25       # plot colours, not text greys
    assert colored.mean() > 0.002, "screenshot shows no coloured plot pixels"


def _with_figures_data(rep: dict) -> dict:
    """The synthetic report plus what the README's tables read that a bench alone does not write: a validation
    block, a full-pipeline budget row and a ratio to a baseline release."""
    ok = {"name": "blendshapes.onnx.fp32", "model": "blendshapes", "format": "onnx", "precision": "fp32",
          "runtime": "onnxruntime", "bytes": 2_000_000, "status": "ok", "reason": "", "max_abs": 2.5e-5,
          "dmne_clean": 0.0, "dmne_noisy": -0.0001, "passed": True, "gating": False,
          "checks": [{"metric": "max_abs", "value": 2.5e-5, "threshold": 1e-4, "op": "<=", "passed": True,
                      "ratio": 0.25}],
          "limiting": {"metric": "max_abs", "value": 2.5e-5, "threshold": 1e-4, "op": "<=", "ratio": 0.25,
                       "passed": True, "output": None, "worst": None}}
    bad = {**ok, "name": "blendshapes.onnx.int8-dynamic", "precision": "int8-dynamic", "bytes": 600_000,
           "status": "failed", "reason": "cannot load: truncated file", "max_abs": None, "passed": False,
           "gating": True, "checks": [], "limiting": None}
    full = {"pipeline": "full", "variant": "full.onnx.fp32", "backend": "onnxruntime", "threads": 1,
            "stages": {"landmarks": 2.5, "blendshapes": 1.1}, "pre_post_ms": 1.0, "p90_ms": 4.6, "budget_ms": 33.3,
            "headroom_ms": 28.7, "fps": 217.4, "passed": True, "device": "this-machine", "release": "ours"}
    ratio = {"model": "blendshapes", "variant": "blendshapes.tflite.fp32", "baseline": "mediapipe.blendshapes.tflite.fp16",
             "backend": "litert", "threads": 1, "ours_p50_ms": 0.4, "baseline_p50_ms": 0.6, "ratio_p50": 0.667,
             "ratio_lo": 0.6, "ratio_hi": 0.74, "ratio_p90": 0.7}
    return {**rep, "validation": {"n": 16, "variants": [ok, bad]}, "budget": rep["budget"] + [full],
            "baseline_ratios": [ratio, {**ratio, "backend": "tflite-runtime"}]}


def test_readme_tables_from_stored_runs(tmp_path, capsys):
    first = write_report(_with_figures_data(synthetic_report("20250101T000000Z-0001")), tmp_path)
    second = write_report(_with_figures_data(synthetic_report("20250102T000000Z-0002", seed=1)), tmp_path)
    assert main(["report", "--tables", str(first), str(second), "--backend", "litert"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("<!-- blendbench report ") and "run 20250101T000000Z-0001, 20250102T000000Z-0002 -->" in out
    assert "| blendshapes.onnx.fp32 | onnxruntime | 2,000,000 (100 %) | 2.5e-05 | +0.000 / -0.000 | " \
           "max_abs 2.5e-05 / 0.0001 | PASS |" in out
    assert "| blendshapes.onnx.int8-dynamic | onnxruntime | 600,000 (30 %) | – | – | cannot load: truncated file | FAIL |" \
        in out
    assert "| blendshapes.tflite.fp32 | litert | failed: worker crashed: signal 11 (SIGSEGV) |" not in out  # 1 thread ok
    assert "| blendshapes.onnx.fp32 | onnxruntime | ok | " in out
    assert "| full | full.onnx.fp32 | ours | onnxruntime | 1 | landmarks x1, blendshapes x1 | – | 2.50 | 1.10 | 1.00 | 4.60 | PASS |" in out
    assert "| blendshapes | blendshapes.tflite.fp32 | mediapipe.blendshapes.tflite.fp16 | litert | 1 |" in out
    assert "tflite-runtime | 1 | 0.400" not in out                                   # --backend litert
    wall = out[out.index("## Wall time and steps (seconds)"):]
    assert "| 20250101T000000Z-0001 | 0.0 min (1 s) | 1 |" in wall and "| 20250102T000000Z-0002 |" in wall
    assert main(["report", str(second), "--table", "int8", "--backend", "onnxruntime"]) == 0
    int8 = capsys.readouterr().out
    assert "## int8 / fp32 on onnxruntime" in int8 and "| blendshapes | 1 | " in int8
    for argv, msg in ((["--table", "nope"], "--table nope: unknown"), (["--tables", "--model", "x"], "--model x"),
                      ([str(first), "--example", str(tmp_path / "ex")], "--example writes the report of one run")):
        assert main(["report", str(second), *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and msg in err[0], err


def test_example_report_is_small_and_complete(tmp_path, capsys):
    run_dir = write_report(_with_figures_data(synthetic_report()), tmp_path / "reports")
    out = tmp_path / "example"
    (out).mkdir()
    (out / "stale.png").write_bytes(PNG_MAGIC)                  # a plot of an earlier example is not left behind
    assert main(["report", str(run_dir), "--example", str(out)]) == 0
    assert "example report in" in capsys.readouterr().out
    files = sorted(p.name for p in out.iterdir())
    pngs = [f for f in files if f.endswith(".png")]
    assert "report.md" in files and 1 <= len(pngs) <= 3 and "stale.png" not in files
    assert sum(p.stat().st_size for p in out.iterdir()) < 1_000_000
    md = (out / "report.md").read_text()
    assert md.startswith(f"# Example report: run {run_dir.name}")
    for title in ("## Summary", "## Steps", "## Validation: blendshapes", "## Bench rows: blendshapes, 1 thread",
                  "## Full pipeline budget (this-machine)", "## Latency ratio ours / MediaPipe (same run)", "## Plots"):
        assert title in md, title
    assert "tflite-runtime | 1 | 0.400" not in md                                        # LiteRT ratios only
    for png in pngs:
        assert f"]({png})" in md and (out / png).read_bytes().startswith(PNG_MAGIC)


def _with_profiles(rep: dict) -> dict:
    prof = {"total_ms": 1.0, "unit_ms": "wall", "method": "synthetic", "by_type": {"Conv": 0.7, "Add": 0.3},
            "ops": [{"name": "conv1", "type": "Conv", "ms": 0.7}, {"name": "add1", "type": "Add", "ms": 0.3}]}
    rows = [{**r, "op_profile": prof} if r["status"] == "ok" and r["threads"] == 1 else r for r in rep["rows"]]
    return {**rep, "rows": rows}


def test_first_screen_decides_per_model_and_the_rest_is_one_click_down(tmp_path):
    rep = _with_profiles(_with_figures_data(synthetic_report()))
    run_dir = write_report(rep, tmp_path)
    md = (run_dir / "report.md").read_text()
    assert md.index("## First screen: per model") < md.index("## Summary")
    line = next(ln for ln in md.splitlines() if ln.startswith("| blendshapes | FAIL |"))
    # 1 failed row (tflite fp32 on litert at 2 threads) and 1 failed gating validation check, both named
    assert "1 row(s) failed (tflite.fp32 on litert: worker crashed: signal 11 (SIGSEGV))" in line
    assert "1 validation check(s) failed (onnx.int8-dynamic)" in line
    assert "| 7 of 10 |" in line                   # 10 rows: 2 skipped, 1 crashed (not measured), 7 ok
    assert "onnxruntime: onnx.int8-dynamic t=2" in line and "0.6 MB" in line     # fastest ort row, its file size
    assert "no release baseline" in line and "PASS this-machine: full full.onnx.fp32 on onnxruntime t=1" in line
    html = (run_dir / "report.html").read_text()
    assert html.index("First screen: per model") < html.index("id='plots'") < html.index("id='model-blendshapes'")
    assert "<details id='model-blendshapes'>" in html and "<details id='run'>" in html
    assert "Top ops:" not in html and "href='ops.html#ops-blendshapes'" in html          # per-op tables apart
    ops = (run_dir / "ops.html").read_text()
    assert "Top ops: blendshapes onnx on onnxruntime" in ops and "id='ops-blendshapes'" in ops
    assert (run_dir / "ops.md").read_text().count("## Per-op profile: ") >= 2
    # a run with the release A/B shows it; re-rendered without profiles, the ops pages go
    rep2 = {**_with_figures_data(synthetic_report("20250101T000000Z-0002")),
            "release_ab": {"baseline": "v1.0", "models": {"blendshapes": {"summary": "SAME (3 % margin)"}}}}
    run2 = write_report(rep2, tmp_path)
    assert "vs v1.0: SAME (3 % margin)" in (run2 / "report.md").read_text() and not (run2 / "ops.html").exists()


def test_plan_section_lists_what_ran_what_rotated_and_when(tmp_path):
    from harness.timing.rotation import Rotating, plan_night
    items = [Rotating("video", 3, 160.0, "v"), Rotating("op-profiles", 7, 90.0, "p")]
    past = [{"run_id": "r0", "created": "2026-12-21", "seconds": 500.0,
             "plan": {"items": {"op-profiles": {"runs": True, "seconds": 30.0}}}}]
    plan = plan_night(550.0, past, items=items)
    rep = {**synthetic_report(), "plan": plan.record()}
    md = (write_report(rep, tmp_path) / "report.md").read_text()
    sec = md[md.index("## Tonight's plan: what ran, what rotated"):]
    assert "| op-profiles | rotated | rotated: 500 s > budget 550 s" not in sec
    assert "| video | rotated | rotated: 630 s > budget 550 s; due in 1 night(s) | never |" in sec
    assert "| op-profiles | ran | fits the budget (500 of 550 s) | r0 (2026-12-21) | 7 | 30 |" in sec
    assert "budget 550 s; planned 500 s (fixed work 470 s)" in sec


def test_history_site_over_stored_runs_marks_a_step_and_links_each_report(tmp_path, capsys):
    from harness.history.store import History
    db = tmp_path / "h.sqlite"
    with History(db) as h:
        for i in range(6):
            rep = synthetic_report(f"2025010{i + 1}T000000Z-000{i}", seed=i)
            for r in rep["rows"]:
                if r.get("p50_ms") and r["variant"] == "blendshapes.onnx.fp32" and r["threads"] == 1 and i >= 3:
                    r["p50_ms"] *= 1.6                          # a step: this row 60 % slower from the 4th run on
            rep["created"] = f"2025-01-0{i + 1}T00:00:00+00:00"
            run_dir = tmp_path / "reports" / rep["run_id"]          # report.json and a stand-in page, no plots
            run_dir.mkdir(parents=True)
            (run_dir / "report.json").write_text(json.dumps(rep, default=str))
            (run_dir / "report.html").write_text("<html></html>")
            h.store_run(rep, run_dir / "report.json")
    out = tmp_path / "site"
    assert main(["report", "--history", str(out), "--db", str(db)]) == 0
    said = capsys.readouterr().out
    assert "(6 quick runs, 1 model pages" in said
    index = (out / "index.html").read_text()
    assert index.count("href='../reports/2025010") == 6 and "blendbench history: 6 quick runs" in index
    page = (out / "blendshapes.html").read_text()
    assert "<h2 id='blendshapes.onnx.fp32'>" in page and (out / "img" / "blendshapes.onnx.fp32.png").is_file()
    try:
        import harness.history.changepoints  # noqa: F401
        import ruptures  # noqa: F401
    except ImportError:
        assert "no change points marked" in page
    else:
        section = page[page.index("<h2 id='blendshapes.onnx.fp32'>"):].split("<h2")[1]
        assert "20250104T000000Z-0003" in section and "onnxruntime" in section          # the step, from its run on
    assert main(["report", "--history", str(out), "--db", str(tmp_path / "none.sqlite")]) == 2
    assert "no history database" in capsys.readouterr().err


def test_phone_recommendation_takes_the_aarch64_verdict():
    from harness.report.first_screen import phone_recommendation
    row = lambda v, b, st, ms=None: {"model": "landmarks", "variant": f"landmarks.tflite.{v}", "backend": b,  # noqa: E731
                                     "status": st, "p50_ms": ms, "threads": 1, "qemu_cpu": "cortex-a76"}
    rows = [row("int8-static", "litert", "ok", 2.0), row("fp16", "litert", "ok", 2.4), row("fp32", "litert", "ok", 2.5),
            row("int8-static", "litert-arm64", "failed"), row("fp32", "litert-arm64", "ok")]
    got = phone_recommendation({"rows": rows}, "landmarks")
    # the fastest on x86 failed on aarch64: the phone gets fp32, and the cell says why not the two faster ones
    assert got.startswith("tflite.fp32 (aarch64 kernels within bounds, qemu cortex-a76; x86 LiteRT t=1 2.50 ms)")
    assert "failed on aarch64: tflite.int8-static" in got and "not checked on aarch64 tonight: tflite.fp16" in got
    assert phone_recommendation({"rows": rows[:3]}, "landmarks") == "no aarch64 row tonight"
    assert phone_recommendation({"rows": rows[:4]}, "landmarks") == \
        "no variant within bounds on aarch64 tonight (failed: tflite.int8-static)"
