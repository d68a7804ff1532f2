"""What did an upgrade of one runtime do to each variant: the previous release (a side venv) against the
current one, latency and accuracy, in one run.

:func:`runtime_ab` runs, for every variant of an artifact folder that the runtime loads:

* accuracy first: both runtimes on the same held-out samples (``n`` per set, clean and noisy, seed ``seed``;
  validate's engine, ``harness.gate.accuracy.evaluate_variants``), each against the variant's reference, per
  output in its own units (``harness.gate.output_metrics``: the worst coefficient's p99, the rotation's p99 in
  degrees, the landmarks' p99 in pixels) and judged on the gate's bounds (``harness.gate.bounds.judge``); beside
  them ``max |old - new|`` per output, and the paired per-sample difference new - old of each output's error with
  a bootstrap interval (``harness.imports.ratios.paired_mean_ci``). Bit-identical outputs say "identical".
* latency: one bench run (``harness.timing.bench.run_bench``) of both backends, so repeat i of the old and the
  new row of a variant ran in the same round-robin pass (1-thread rows side by side on 2 cores), and the ratio
  new / old is paired per pass (``harness.imports.ratios.ratio_ci`` on each repeat's statistic,
  ``harness.history.statistic.repeat_stat``: p10). The first-thread-count rows reuse the accuracy step's outputs.

The latency verdict rule is the release A/B's (``harness.release.ab.ab_verdict``, docs/regression.md, fixed
before any figure was measured): the 95 % Student t interval of the mean per-pass log ratio new / old against the
equivalence margin δ = 3 % (``MARGIN``): SLOWER above 1 + δ, FASTER below 1 / (1 + δ), SAME inside, UNKNOWN
across an edge or with fewer than 2 repeats. Its unit of replication is one pass (one worker process per row and
runtime); the release A/B's finer ABBA pairing inside one worker cannot pair two interpreters. A row still
UNKNOWN gets another bench run of its variants (a round, its passes added to the pairs), up to ``MAX_ROUNDS`` in
all while the extra rounds fit in ``ROUND_BUDGET_S`` (each predicted from the first round's time); then it stays
UNKNOWN and says after how many rounds. The command exits 1 when a variant is SLOWER or the new runtime misses a
bound the old one met.
"""
from __future__ import annotations

import math
import tempfile
import time
import zlib
from pathlib import Path

import numpy as np

from models.errors import BadInput

from harness.backends.litert_previous import LiteRTPreviousBackend
from harness.backends.onnxruntime_previous import OnnxRuntimePreviousBackend
from harness.imports.ratios import paired_mean_ci
from harness.history.statistic import repeat_stat
from harness.release.ab import MARGIN, ab_verdict

# ``--runtime`` spellings: (distribution, version) -> the side-venv backend of that release
PREVIOUS = {("onnxruntime", OnnxRuntimePreviousBackend.env.requirements[-1].split("==")[1]): OnnxRuntimePreviousBackend,
            ("ai-edge-litert", LiteRTPreviousBackend.env.requirements[-1].split("==")[1]): LiteRTPreviousBackend}
ALIASES = {"onnxruntime": "onnxruntime", "ort": "onnxruntime", "ai-edge-litert": "ai-edge-litert",
           "litert": "ai-edge-litert"}
MIN_REPEATS = 2
MAX_ROUNDS = 3             # bench runs in all: the first, then at most two more of the rows still UNKNOWN
ROUND_BUDGET_S = 900.0     # seconds the extra rounds may take (each one predicted from the first round's time)
# each output kind's figure in the table: the p99 over samples of its error, in its own units
HEADLINE = {"coefficients": "coef_p99", "rotation6d": "rot_p99_deg", "points": "point_p99_px"}


def resolve_runtime(spec: str) -> type:
    """The side-venv backend class of ``dist==version`` (``onnxruntime==1.31.1``, ``ai-edge-litert==2.2.0``;
    ``litert`` for ai-edge-litert); BadInput naming the known ones otherwise."""
    dist, sep, version = spec.strip().partition("==")
    known = ", ".join(f"{d}=={v}" for d, v in PREVIOUS)
    cls = PREVIOUS.get((ALIASES.get(dist.strip().lower(), dist), version.strip())) if sep else None
    if cls is None:
        raise BadInput(f"--runtime {spec!r}: no side environment for it; known: {known} (another release is a "
                       f"row in harness/runtimes.py SIDE_ENVS and a backend in harness/backends/)")
    return cls


def ensure_env(cls: type, log=print) -> None:
    """Build the side venv of ``cls`` on first use, saying so (one progress line, then pip's)."""
    env = cls.env
    if env.ready():
        return
    log(f"{env.name}: not set up yet: building it now (python -m venv; pip install {' '.join(env.requirements)}; "
        f"about a minute or two)")
    try:
        env.setup(log=log)
    except Exception as e:      # pip / venv failures: one line, not a traceback
        raise BadInput(f"{env.name}: setup failed: {e}") from None


def _variants(artifact_dir: Path, fmt: str, only_models) -> list:
    from harness.gate.accuracy import manifest_variants, select_models
    from quantization.manifest import load_manifest
    vs = [v for v in manifest_variants(load_manifest(artifact_dir), artifact_dir) if v.format == fmt]
    if only_models:
        vs = select_models(vs, only_models, artifact_dir)
    if not vs:
        raise BadInput(f"{artifact_dir}: no {fmt} variant to compare")
    return vs


def sample_errors(kind: str, ref: np.ndarray, out: np.ndarray) -> np.ndarray:
    """(N,) one error per sample in the output's own units: coefficients the largest |error| of a sample's
    coefficients, a rotation its angle in degrees, points their mean 2D distance in pixels, else the mean |error|."""
    from harness.gate.output_metrics import rotation_angle_deg
    ref, out = np.asarray(ref, np.float64), np.asarray(out, np.float64)
    n = len(ref)
    if kind == "rotation6d":
        return rotation_angle_deg(ref, out)
    if kind == "points":
        return np.linalg.norm((out - ref).reshape(n, -1, ref.shape[-1])[..., :2], axis=-1).mean(1)
    d = np.abs(out - ref).reshape(n, -1)
    return d.max(1) if kind == "coefficients" else d.mean(1)


def output_ab(spec, ref: dict, old: dict, new: dict, seed: int = 0) -> list[dict]:
    """Per output of ``spec``: each runtime's task metrics against the reference, max |old - new|, and the paired
    per-sample error difference new - old with its interval. ``ref`` / ``old`` / ``new``: {set: {output: array}}
    on the same samples. Pure."""
    from harness.gate.output_metrics import EVAL_SETS, metrics_of_output
    cat = lambda d, k: np.concatenate([d[s][k] for s in EVAL_SETS if s in d])  # noqa: E731
    out = []
    for t in spec.outputs:
        if not all(t.name in d.get("clean", {}) for d in (ref, old, new)):
            continue
        kind, labels = getattr(t, "kind", ""), getattr(t, "labels", ())
        r, a, b = cat(ref, t.name), cat(old, t.name), cat(new, t.name)
        m_old, m_new = metrics_of_output(kind, r, a, labels), metrics_of_output(kind, r, b, labels)
        metric = HEADLINE.get(kind, "value_p99")
        diff = float(np.max(np.abs(a.astype(np.float64) - b.astype(np.float64)))) if a.size else 0.0
        ci = paired_mean_ci(sample_errors(kind, r, a), sample_errors(kind, r, b), seed=seed)
        out.append({"output": t.name, "kind": kind, "metric": metric, "old": m_old[metric], "new": m_new[metric],
                    "max_abs_old_new": diff, "identical": diff == 0.0, "samples": int(len(r)),
                    "error_delta": ci["delta"], "error_delta_lo": ci["lo"], "error_delta_hi": ci["hi"]})
    return out


def _accuracy_ab(variants: list, old_cls: type, new_cls: type, models, n: int, seed: int, work: Path, timeout: float,
              thresholds: dict, step) -> dict:
    """{variant name: {"old", "new" (status, reason, failures), "outputs": output_ab(...), "verdict"}}: both
    runtimes on the same held-out samples, their outputs remembered for the bench's first-thread rows."""
    from harness.gate import eval_cache
    from harness.gate.accuracy import evaluate_variants
    from harness.gate.bounds import judge
    rows = evaluate_variants(variants, [new_cls, old_cls], models, n, seed, work, timeout, on_step=step)
    by = {(r["name"], r["backend"]): r for r in rows}
    out = {}
    for v in variants:
        spec = models.spec(v.model)
        ref_v = models.reference(v.model, work, of=v)
        sides, outs = {}, {}
        for side, cls in (("old", old_cls), ("new", new_cls)):
            r = by.get((v.name, cls.name), {})
            failed = judge(r["metrics"], thresholds, v.model, v.precision, spec.outputs) \
                if r.get("metrics") else None
            sides[side] = {"status": r.get("status", "failed"), "reason": r.get("reason", ""),
                           "version": r.get("backend_version"),
                           "over_bounds": bool(failed and failed.get("failures"))}
            outs[side] = eval_cache.measured_outputs(v, cls.name, 1, spec, n, seed)
        ref_name = "torch" if ref_v.format == "torch" else None
        ref = eval_cache.measured_outputs(ref_v, ref_name or _primary(ref_v.format), 1, spec, n, seed)
        entry = {**sides_summary(sides), "old": sides["old"], "new": sides["new"], "outputs": []}
        if ref is not None and outs["old"] is not None and outs["new"] is not None:
            entry["outputs"] = output_ab(spec, ref, outs["old"], outs["new"], seed=zlib.crc32(v.name.encode()))
            entry["identical"] = all(o["identical"] for o in entry["outputs"])
        out[v.name] = entry
    return out


def _primary(fmt: str) -> str:
    from harness.backends import PRIMARY
    return PRIMARY[fmt]


def sides_summary(sides: dict) -> dict:
    """The accuracy verdict of one variant from both runtimes' bound checks. Pure."""
    o, n = sides["old"], sides["new"]
    if o["status"] != "ok" or n["status"] != "ok":
        bad = [f"{k}: {s['status']} ({s['reason'][:100]})" for k, s in sides.items() if s["status"] != "ok"]
        return {"accuracy_verdict": "not compared", "accuracy_why": "; ".join(bad)}
    word = {(False, False): "both within bounds", (False, True): "NEW OVER BOUNDS (old within)",
            (True, False): "old over bounds, new within", (True, True): "both over bounds"}
    return {"accuracy_verdict": word[(o["over_bounds"], n["over_bounds"])], "accuracy_why": ""}


def paired_latency(old: dict, new: dict, stat: str, margin: float = MARGIN) -> dict:
    """Ratio new / old of one variant x threads from each repeat's ``stat``, paired by pass (repeat i of both
    rows ran in pass i), its 95 % interval and the verdict (module docstring). Pure."""
    a, b = old.get(f"repeat_{stat}_ms") or [], new.get(f"repeat_{stat}_ms") or []
    pairs = [(x, y) for x, y in zip(a, b) if x and y and x > 0 and y > 0]
    res = {"statistic": stat, "repeats": len(pairs), "old_ms": None, "new_ms": None, "ratio": None, "lo": None,
           "hi": None}
    # timed, whatever its accuracy: a row outside its bounds keeps its latency (and its structured failures)
    timed = lambda r: r.get("status") == "ok" or bool(r.get("failures"))  # noqa: E731
    if not (timed(old) and timed(new)):
        why = "; ".join(f"{k}: {r.get('status')} ({(r.get('reason') or '')[:100]})"
                        for k, r in (("old", old), ("new", new)) if not timed(r))
        return {**res, "verdict": "UNKNOWN", "why": f"not timed: {why}"}
    if not pairs:
        return {**res, "verdict": "UNKNOWN", "why": "no paired repeats"}
    xs, ys = [p[0] for p in pairs], [p[1] for p in pairs]
    v = ab_verdict([math.log(y / x) for x, y in pairs], margin=margin)
    res.update(old_ms=float(np.median(xs)), new_ms=float(np.median(ys)), ratio=v["ratio"], lo=v["lo"], hi=v["hi"])
    return {**res, "verdict": v["verdict"], "why": "" if v["lo"] is not None else f"{len(pairs)} repeat: no interval"}


def runtime_ab(artifact_dir, runtime: str, threads=(1, 2), repeats: int = 5, n: int = 64, seed: int = 7,
               margin: float = MARGIN, only_models=None, config=None, timeout: float = 180.0,
               progress: bool = True, log=print, max_rounds: int = MAX_ROUNDS,
               budget_s: float = ROUND_BUDGET_S) -> dict:
    """The A/B document (``--json``): what was compared, per variant x threads the latency pair and per variant
    the accuracy entry (module docstring). UNKNOWN rows get more bench runs of ``repeats`` passes (rounds), up to
    ``max_rounds`` in all, while the extra rounds fit in ``budget_s`` seconds (each predicted from the first)."""
    from harness.gate.accuracy import Models
    from harness.gate.bounds import load_thresholds
    from harness.progress import Steps
    from harness.timing.bench import run_bench
    from harness.backends import BACKENDS
    if repeats < MIN_REPEATS:
        raise BadInput(f"--repeats {repeats}: a paired interval needs at least {MIN_REPEATS}")
    artifact_dir = Path(artifact_dir)
    if not (artifact_dir / "manifest.json").is_file():
        raise BadInput(f"{artifact_dir}: not an artifact folder (no manifest.json)")
    old_cls = resolve_runtime(runtime)
    new_cls = BACKENDS[old_cls.current]
    ok, why = new_cls().available()
    if not ok:
        raise BadInput(f"{new_cls.name}: {why}")
    ensure_env(old_cls, log)
    fmt = old_cls.formats[0]
    variants = _variants(artifact_dir, fmt, only_models)
    models, thresholds = Models(), load_thresholds(config)
    with tempfile.TemporaryDirectory(prefix="bb-runtime-ab-") as tmp:
        with Steps(progress, 2 * len(variants) + len({v.model for v in variants}), "accuracy") as step:
            acc = _accuracy_ab(variants, old_cls, new_cls, models, n, seed, Path(tmp), timeout, thresholds, step)
    t0 = time.monotonic()
    res = run_bench(artifact_dir, backends=[new_cls, old_cls], threads=threads, repeats=repeats, n_eval=n,
                    seed=seed, progress=progress, op_profiles=False, config=config,
                    only_models=sorted({v.model for v in variants}), timeout=timeout)
    first_s = time.monotonic() - t0
    rows = [r for r in res["rows"] if r["variant"] in {v.name for v in variants}]
    stat = repeat_stat([rows])
    pairs = {(r["variant"], int(r["threads"])): _row_pair(rows, r["variant"], int(r["threads"]), old_cls, new_cls)
             for r in rows}
    latency = _judge_all(variants, threads, pairs, stat, margin)
    rounds = _more_rounds(artifact_dir, variants, latency, pairs, (old_cls, new_cls), stat, margin,
                          dict(repeats=repeats, seed=seed, timeout=timeout, progress=progress),
                          first_s, max_rounds, budget_s, log)
    latency = _judge_all(variants, threads, pairs, stat, margin, rounds)
    return {"runtime": {"dist": next(d for (d, _), c in PREVIOUS.items() if c is old_cls),
                        "old": res["versions"].get(old_cls.name), "new": res["versions"].get(new_cls.name),
                        "old_backend": old_cls.name, "new_backend": new_cls.name},
            "artifacts": str(artifact_dir), "latency": latency, "accuracy": acc, "margin": margin,
            "protocol": {"repeats": repeats, "threads": list(threads), "n_per_set": n, "seed": seed,
                         "statistic": f"{stat} per repeat", "pairing": "per round-robin pass of one bench run",
                         "rounds": max(rounds.values(), default=1), "max_rounds": max_rounds,
                         "budget_s": budget_s, "first_round_s": round(first_s, 1)},
            "machine": res["machine"],
            "exit": 1 if any(x["verdict"] == "SLOWER" for x in latency)
            or any(a["accuracy_verdict"].startswith("NEW OVER") for a in acc.values()) else 0}


def _row_pair(rows: list[dict], variant: str, t: int, old_cls, new_cls) -> tuple[dict, dict]:
    """The (old, new) rows of one variant x threads of a bench run ({} where missing)."""
    pick = lambda name: next((r for r in rows if (r["variant"], r["backend"], int(r["threads"])) ==  # noqa: E731
                              (variant, name, t)), {})
    return pick(old_cls.name), pick(new_cls.name)


def _merged(a: tuple[dict, dict], b: tuple[dict, dict], stat: str) -> tuple[dict, dict]:
    """Two rounds' (old, new) rows as one pair of rows: each round's passes kept paired (cut to the shorter side),
    the first round's status unless the later round's rows were not timed (then its passes are left out)."""
    key = f"repeat_{stat}_ms"
    if not all(r.get(key) for r in b):
        return a
    n_a = min(len(r.get(key) or []) for r in a)
    n_b = min(len(r[key]) for r in b)
    return tuple({**ra, key: list(ra.get(key) or [])[:n_a] + list(rb[key])[:n_b]} for ra, rb in zip(a, b))


def _judge_all(variants, threads, pairs: dict, stat: str, margin: float, rounds: dict | None = None) -> list[dict]:
    out = []
    for v in variants:
        for t in threads:
            o, w = pairs.get((v.name, int(t)), ({}, {}))
            x = {"variant": v.name, "model": v.model, "precision": v.precision, "threads": int(t),
                 **paired_latency(o, w, stat, margin), "rounds": (rounds or {}).get((v.name, int(t)), 1)}
            if x["verdict"] == "UNKNOWN" and not x["why"] and x["rounds"] > 1:
                x["why"] = f"after {x['rounds']} rounds, {x['repeats']} passes"
            out.append(x)
    return out


def _more_rounds(artifact_dir: Path, variants, latency, pairs, classes, stat, margin, bench_kw, first_s: float,
                 max_rounds: int, budget_s: float, log) -> dict:
    """Bench the variants still UNKNOWN again (a folder of just those files), adding each round's paired passes to
    ``pairs`` in place, while a round predicted from the first round's time fits in ``budget_s``; {(variant,
    threads): rounds run}. Rows not timed (a crash) are not retried."""
    from harness.timing.bench import run_bench
    from quantization.manifest import load_manifest, write_manifest
    rounds = {(x["variant"], x["threads"]): 1 for x in latency}
    spent, total = 0.0, max(1, len(latency))
    for k in range(2, max_rounds + 1):
        todo = {(x["variant"], x["threads"]) for x in latency if x["verdict"] == "UNKNOWN" and x["lo"] is not None}
        guess = first_s * len(todo) / total
        if not todo or spent + guess > budget_s:
            if todo:
                log(f"runtime A/B: {len(todo)} rows stay UNKNOWN: round {k} (~{guess:.0f} s) would pass the "
                    f"{budget_s:.0f} s budget of the extra rounds")
            break
        log(f"runtime A/B: round {k} of at most {max_rounds} for {len(todo)} UNKNOWN rows (~{guess:.0f} s)")
        t0 = time.monotonic()
        with tempfile.TemporaryDirectory(prefix="bb-runtime-ab-round-") as tmp:
            m = load_manifest(artifact_dir)
            keep = [e for e in m["variants"] if e["name"] in {name for name, _ in todo}]
            for e in keep:
                (Path(tmp) / e["path"]).parent.mkdir(parents=True, exist_ok=True)
                (Path(tmp) / e["path"]).symlink_to((artifact_dir / e["path"]).resolve())
            write_manifest(Path(tmp), {**m, "variants": keep})
            res = run_bench(tmp, backends=list(classes[::-1]), threads=sorted({t for _, t in todo}),
                            accuracy=False, op_profiles=False, **bench_kw)
        spent += time.monotonic() - t0
        for key in todo:
            pairs[key] = _merged(pairs[key], _row_pair(res["rows"], *key, *classes), stat)
            rounds[key] = k
        latency = _judge_all(variants, sorted({t for _, t in rounds}), pairs, stat, margin, rounds)
    return rounds


def _num(x, fmt: str) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)


def latency_table(doc: dict) -> list[str]:
    rt = doc["runtime"]
    lines = [f"| variant | thr | {rt['old_backend']} ms | {rt['new_backend']} {rt['new']} ms | new/old | 95 % interval "
             f"| repeats | verdict |", "|---|---|---|---|---|---|---|---|"]
    for x in doc["latency"]:
        iv = "–" if x["lo"] is None else f"[{x['lo']:.3f}, {x['hi']:.3f}]"
        lines.append(f"| {x['variant']} | {x['threads']} | {_num(x['old_ms'], '.3f')} | {_num(x['new_ms'], '.3f')} "
                     f"| {_num(x['ratio'], '.3f')} | {iv} | {x['repeats']} | {x['verdict']}"
                     f"{' (' + x['why'] + ')' if x['why'] else ''} |")
    return lines


def accuracy_table(doc: dict) -> list[str]:
    lines = ["| variant | output | metric (vs reference) | old | new | max abs old-new | per-sample error new-old "
             "[95 %] | accuracy |", "|---|---|---|---|---|---|---|---|"]
    for name, a in doc["accuracy"].items():
        if not a["outputs"]:
            lines.append(f"| {name} | – | – | – | – | – | – | {a['accuracy_verdict']} {a['accuracy_why']} "
                         f"|")
        for o in a["outputs"]:
            d = ("identical" if o["identical"] else
                 f"{o['error_delta']:+.3g} [{_num(o['error_delta_lo'], '+.3g')}, {_num(o['error_delta_hi'], '+.3g')}]")
            lines.append(f"| {name} | {o['output']} | {o['metric']} | {o['old']:.4g} | {o['new']:.4g} "
                         f"| {o['max_abs_old_new']:.3g} | {d} | {a['accuracy_verdict']} |")
    return lines


def ab_summary(doc: dict) -> str:
    rt, lat = doc["runtime"], doc["latency"]
    count = {v: sum(x["verdict"] == v for x in lat) for v in ("SLOWER", "FASTER", "SAME", "UNKNOWN")}
    same_bits = sum(bool(a.get("identical")) for a in doc["accuracy"].values())
    return (f"runtime A/B {rt['dist']} {rt['old']} -> {rt['new']} on {doc['artifacts']}: "
            + ", ".join(f"{n} {v}" for v, n in count.items())
            + f" of {len(lat)} variant x threads (paired ratio new/old, {doc['protocol']['statistic']}, "
            f"{doc['protocol']['repeats']} repeats, margin {100 * doc['margin']:g} %); outputs bit-identical "
            f"in {same_bits} of {len(doc['accuracy'])} variants ({doc['protocol']['n_per_set']} samples per set); "
            f"machine.isa {doc['machine'].get('isa')!r}, loadavg at the end {doc['machine'].get('loadavg_end')}")


def render(doc: dict) -> str:
    return "\n".join(["Latency", "", *latency_table(doc), "", "Accuracy", "", *accuracy_table(doc), "",
                      ab_summary(doc)])


def run_command(args) -> int:
    """``blendbench compare --runtime DIST==OLD A``: the table (or ``--json``), exit 1 on SLOWER or a new miss."""
    import json
    import sys
    from harness.gate.validate import json_clean
    if args.b is not None:
        raise BadInput("--runtime compares one artifact folder on two runtime releases: give A only")
    doc = runtime_ab(args.a, args.runtime, threads=tuple(args.threads or (1, 2)),
                     repeats=args.repeats or (3 if args.quick else 5), n=args.n or (32 if args.quick else 64),
                     only_models=args.models, config=args.config, progress=not args.json,
                     log=lambda msg: print(msg, file=sys.stderr))      # stdout: the table or the JSON alone
    print(json.dumps(json_clean(doc), indent=1) if args.json else render(doc))
    return doc["exit"]
