"""``blendbench release tag NAME [ARTIFACT_DIR]`` / ``release list`` / ``release show NAME`` / ``release ab``."""
from __future__ import annotations

import argparse
import json


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "release", help="Tag, list and show named releases (artifact files kept by sha256); A/B a folder against one.",
        description="A release is a named set of artifact files kept by sha256 in the release store "
                    "(.cache/releases/, or $BLENDBENCH_RELEASES, or --store) with their manifest, the runtime "
                    "versions (onnxruntime, ai-edge-litert, ...), the timing protocol and the machine's ISA. "
                    "The nightly benches every current file against its counterpart in the newest release "
                    "(or --baseline NAME): docs/regression.md, 'Release A/B'.")
    sub = p.add_subparsers(dest="release_command", metavar="ACTION")
    t = sub.add_parser("tag", help="keep ARTIFACT_DIR's files as release NAME")
    t.add_argument("name", metavar="NAME")
    t.add_argument("artifact_dir", nargs="?", default="artifacts", metavar="ARTIFACT_DIR",
                   help="an export's folder (manifest.json; default: artifacts)")
    t.add_argument("--force", action="store_true", help="replace an existing release of that name")
    ls = sub.add_parser("list", help="every tagged release, oldest first")
    s = sub.add_parser("show", help="one release's provenance and files")
    s.add_argument("name", metavar="NAME")
    s.add_argument("--json", action="store_true", help="print the release record as JSON")
    a = sub.add_parser("ab", help="A/B an artifact folder against a release now (the nightly's step alone)")
    a.add_argument("artifact_dir", metavar="ARTIFACT_DIR")
    a.add_argument("--baseline", metavar="NAME", help="the release to compare with (default: the newest)")
    a.add_argument("--backends", default=None, help="comma-separated A/B backends (default: onnxruntime,litert)")
    a.add_argument("--threads", default="1", help="comma-separated thread counts (default: 1)")
    a.add_argument("--workers", type=int, default=None, help="workers per round (default: the nightly's)")
    a.add_argument("--max-rounds", type=int, default=None, help="rounds while UNKNOWN (default: the nightly's)")
    a.add_argument("--budget-s", type=float, default=None, help="time budget of the whole A/B in seconds")
    a.add_argument("--n", type=int, default=64, help="held-out samples per set of the accuracy A/B (0: none)")
    a.add_argument("--models", default=None, help="comma-separated models (default: all the release has)")
    a.add_argument("--variants", default=None, help="comma-separated manifest names (default: all)")
    a.add_argument("--json", action="store_true", help="print the A/B document as JSON")
    for q in (t, ls, s, a):
        q.add_argument("--store", help="release store folder (default: $BLENDBENCH_RELEASES or .cache/releases)")


def _list(text: str | None, cast=str) -> list | None:
    return None if not text else [cast(x) for x in text.split(",") if x.strip()]


def run(args: argparse.Namespace) -> int:
    from harness.release import store
    from models.errors import BadInput
    cmd = getattr(args, "release_command", None)
    if cmd == "tag":
        doc = store.tag(args.name, args.artifact_dir, args.store, force=args.force)
        print(f"release {doc['name']}: {len(doc['manifest']['variants'])} files from {args.artifact_dir} kept in "
              f"{store.store_dir(args.store)} (isa {doc['machine']['isa']})")
    elif cmd == "list":
        rows = store.releases(args.store)
        for r in rows:
            print(f"{r['name']:24} {r['created']:26} {r['files'] if r['files'] is not None else '?':>4} files  "
                  f"isa {r['isa']}  git {str(r['git_sha'] or '–')[:12]}{'  ' + r['problem'] if r.get('problem') else ''}")
        if not rows:
            print(f"no release in {store.store_dir(args.store)} (blendbench release tag NAME [ARTIFACT_DIR])")
    elif cmd == "show":
        doc = store.load_release(args.name, args.store)
        print(json.dumps(doc, indent=1) if args.json else store.describe_release(doc))
    elif cmd == "ab":
        return _ab(args, store)
    else:
        raise BadInput("release: give an action: tag NAME [ARTIFACT_DIR], list, show NAME or ab ARTIFACT_DIR")
    return 0


def _ab(args, store) -> int:
    from harness.exitcodes import CLEAN, REGRESSION
    from harness.gate.validate import json_clean
    from harness.release.ab import AB_BACKENDS, release_ab
    from harness.report.release_ab import ab_table
    from models.errors import BadInput
    doc = store.baseline(args.baseline, args.store)
    if doc is None:
        raise BadInput(f"no release in {store.store_dir(args.store)}: blendbench release tag NAME first")
    backends = _list(args.backends) or list(AB_BACKENDS)
    unknown = sorted(set(backends) - set(AB_BACKENDS))
    if unknown:
        raise BadInput(f"--backends {','.join(unknown)}: the A/B runs on {', '.join(AB_BACKENDS)}")
    try:
        threads = _list(args.threads, int)
    except ValueError:
        raise BadInput(f"--threads {args.threads!r}: comma-separated integers") from None
    cfg = {k: v for k, v in (("workers", args.workers), ("max_rounds", args.max_rounds),
                             ("budget_s", args.budget_s)) if v is not None}
    measured = _selection(args, doc, backends, threads)
    res = release_ab(args.artifact_dir, doc, store=args.store, backends=backends, threads=threads,
                     measured=measured, cfg=cfg, accuracy_n=args.n or None,
                     progress=None if args.json else print)
    print(json.dumps(json_clean(res), indent=1) if args.json else ab_table(res))
    return REGRESSION if res["slower_shipped"] else CLEAN


def _selection(args, doc: dict, backends: list[str], threads: list[int]) -> set | None:
    """The (variant, backend, threads) that --models / --variants keep (None: every one)."""
    models, variants = _list(args.models), _list(args.variants)
    if not models and not variants:
        return None
    names = [e["name"] for e in doc["manifest"]["variants"]
             if (not models or e["model"] in models) and (not variants or e["name"] in variants)]
    return {(n, b, t) for n in names for b in backends for t in threads}
