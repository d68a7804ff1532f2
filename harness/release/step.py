"""The nightly's release A/B step: the bench's measured rows against the baseline release, in the same run."""
from __future__ import annotations

ACCURACY_N = 64         # held-out samples per set of the accuracy A/B (the quick nightly's validate size)


def ab_skip(baseline: str | None, cluster: str | None, store=None) -> str | None:
    """Why the step does not run (None: it runs)."""
    from harness.release.store import releases
    if cluster:
        return "cluster run: the release A/B times here, the bench rows ran on the device hosts"
    if baseline is None and not [r for r in releases(store) if not r.get("problem")]:
        return "no release tagged (blendbench release tag NAME [ARTIFACT_DIR])"
    return None


def ab_step(out_dir, rows: list[dict], baseline: str | None, threads, backends=None, store=None,
            progress=None) -> dict:
    """The A/B document (``harness.release.ab.release_ab``) of the rows the bench measured (ok, or timed and
    outside their bounds) on the A/B backends, against release ``baseline`` (default: the newest)."""
    from harness.release.ab import release_ab
    from harness.release.store import baseline as find
    measured = {(r["variant"], r["backend"], int(r["threads"])) for r in rows
                if r.get("status") == "ok" or r.get("failures")}
    return release_ab(out_dir, find(baseline, store), store=store, backends=backends, threads=threads or (1,),
                      measured=measured, accuracy_n=ACCURACY_N, progress=progress)


def ab_problem(rep: dict) -> str | None:
    """The nightly summary's line for SLOWER rows of shipped variants (None: none)."""
    doc = rep.get("release_ab") or {}
    bad = doc.get("slower_shipped")
    return f"release A/B: SLOWER than release {doc['release']['name']}: {', '.join(bad)}" if bad else None
