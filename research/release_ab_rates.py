"""The release A/B's rates: a 10 % slower build and an equal-speed rebuild of one file, each A/B'd N times.

    python research/release_ab_rates.py build --release-dir A --variant landmarks.onnx.fp32 --chain K --out DIR
    python research/release_ab_rates.py truth --release NAME --dir DIR --workers 40
    python research/release_ab_rates.py rates --release NAME --dir DIR --runs 10 --json OUT.json

``build`` writes two artifact folders under DIR, each holding the release's manifest with one file changed:
``slow/`` the file plus a chain of K (Add c, Sub c) pairs on its input (a real graph change, the same outputs
to rounding), ``rebuild/`` the file with one weight changed in its last bit (another sha256, the same work).
``truth`` measures the slow build's true ratio by one long interleaved run (the A/B worker protocol with many
workers). ``rates`` runs the nightly-sized A/B (``harness.release.ab.NIGHTLY``, its rounds as the nightly runs
them) ``--runs`` times per build and counts the verdicts. ONNX files, ONNX Runtime, the thread counts given.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _rewrite(src_dir: Path, out: Path, variant: str, change) -> None:
    """``out``: ``src_dir``'s manifest with ``variant``'s file replaced by ``change(onnx model)``."""
    import onnx
    from quantization.manifest import load_manifest, sha256_file, write_manifest
    m = load_manifest(src_dir)
    entry = next(e for e in m["variants"] if e["name"] == variant)
    m["variants"] = [entry]
    model = onnx.load(src_dir / entry["path"])
    change(model)
    dst = out / entry["path"]
    dst.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, dst)
    entry.update(sha256=sha256_file(dst), bytes=dst.stat().st_size)
    write_manifest(out, m)


def add_chain(k: int):
    def change(model):
        from onnx import helper, numpy_helper
        import numpy as np
        g = model.graph
        x = g.input[0].name
        c = numpy_helper.from_array(np.array(0.5, np.float32), "chain_c")
        g.initializer.append(c)
        nodes, cur = [], x
        for i in range(k):
            nodes.append(helper.make_node("Add", [cur, "chain_c"], [f"chain_a{i}"], name=f"chain_add{i}"))
            nodes.append(helper.make_node("Sub", [f"chain_a{i}", "chain_c"], [f"chain_s{i}"], name=f"chain_sub{i}"))
            cur = f"chain_s{i}"
        for n in g.node:
            for j, v in enumerate(n.input):
                if v == x:
                    n.input[j] = cur
        rest = list(g.node)
        del g.node[:]
        g.node.extend(nodes + rest)
    return change


def flip_last_bit(model):
    import numpy as np
    from onnx import numpy_helper
    init = max((t for t in model.graph.initializer if t.data_type == 1), key=lambda t: np.prod(t.dims))
    a = numpy_helper.to_array(init).copy()
    flat = a.reshape(-1).view(np.uint32)
    flat[0] ^= 1
    init.CopyFrom(numpy_helper.from_array(a, init.name))


def build(args) -> None:
    out = Path(args.out)
    for sub, change in (("slow", add_chain(args.chain)), ("rebuild", flip_last_bit)):
        shutil.rmtree(out / sub, ignore_errors=True)
        _rewrite(Path(args.release_dir), out / sub, args.variant, change)
        print(f"{out / sub}: {args.variant} changed ({sub})")


def _ab(args, sub: str, cfg: dict) -> dict:
    from harness.release.ab import release_ab
    from harness.release.store import load_release
    rel = load_release(args.release, args.store)
    return release_ab(Path(args.dir) / sub, rel, store=args.store, backends=[args.backend], threads=args.threads,
                      cfg=cfg, accuracy_n=None)


def truth(args) -> None:
    res = _ab(args, "slow", {"workers": args.workers, "max_rounds": 1, "budget_s": 1e9})
    for r in res["rows"]:
        print(json.dumps({k: r.get(k) for k in ("variant", "backend", "threads", "ratio", "lo", "hi", "workers",
                                                "pairs", "seconds", "logs")}))


def rates(args) -> None:
    import os
    from harness.machine import machine_info
    out = {"machine": machine_info(), "runs": args.runs, "builds": {}}
    for sub in args.builds.split(","):
        got = []
        for i in range(args.runs):
            t0 = time.perf_counter()
            r = _ab(args, sub, {})["rows"][0]
            got.append({k: r.get(k) for k in ("ratio", "lo", "hi", "verdict", "workers", "rounds", "seconds", "logs")}
                       | {"loadavg": os.getloadavg()[0], "wall_s": round(time.perf_counter() - t0, 1)})
            print(sub, i, json.dumps({k: v for k, v in got[-1].items() if k != "logs"}), flush=True)
        counts = {v: sum(g["verdict"] == v for g in got) for v in ("SLOWER", "SAME", "FASTER", "UNKNOWN", "failed")}
        out["builds"][sub] = {"runs": got, "counts": counts}
        print(sub, counts, flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build")
    b.add_argument("--release-dir", required=True)
    b.add_argument("--variant", default="landmarks.onnx.fp32")
    b.add_argument("--chain", type=int, required=True)
    b.add_argument("--out", required=True)
    for name in ("truth", "rates"):
        s = sub.add_parser(name)
        s.add_argument("--release", required=True)
        s.add_argument("--store", default=None)
        s.add_argument("--dir", required=True)
        s.add_argument("--backend", default="onnxruntime")
        s.add_argument("--threads", type=lambda t: [int(x) for x in t.split(",")], default=[1])
        s.add_argument("--workers", type=int, default=40)
        s.add_argument("--runs", type=int, default=10)
        s.add_argument("--json", default=None)
        s.add_argument("--builds", default="slow,rebuild", help="rates: which builds (default: slow,rebuild)")
    args = p.parse_args()
    {"build": build, "truth": truth, "rates": rates}[args.cmd](args)


if __name__ == "__main__":
    main()
