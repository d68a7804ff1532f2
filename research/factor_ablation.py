"""What each realism factor buys: one short fine-tune per factor, on renders and on the unlabelled photos.

    python research/factor_ablation.py train [--runs runs/ablation] [--steps 500] [--only shadows,control]   # ~55 min on 2 cores
    python research/factor_ablation.py table [--runs runs/ablation] [--out reports/factor_ablation]
    python research/factor_ablation.py soup [--runs runs/ablation] [--members control,texture,...] --save SOUP.ckpt
    python research/factor_ablation.py graft --onto BLEND.ckpt --member lashes --lam 0.5 --save OUT.ckpt

``train``: from the shipped landmark weights, one fine-tune per factor of the same budget (``--steps`` x batch
32, lr 5e-4, 70 % tracked crops, half of each batch plain renders, as the shipped fine-tune), whose other half
has only that factor on, plus a ``control`` whose other half is plain too; two at a time, one thread each. A
factor drawn per batch (overlays, camera artefacts, crops) trains on the plain shards; one that changes the
render (texture, light, backgrounds, shadows, lashes) or the pose on its own shards (rendered by the first run that needs them).

``table``: scores every run, the control and the starting weights on the VALIDATION split's renders
(``research/realism_factors.py --split val``: plain, and each factor alone) and on the unlabelled photos
(``research/photo_agreement.py``: distance to MediaPipe's 146 points, % IOD; the camera-man left out of the
summary, as MediaPipe's own mesh there is a guess), and writes what each run did against the control.

``soup``: the mean of the runs' weights (every parameter and BatchNorm statistic; all start from the same
weights, so they stay in one basin: Wortsman et al., "Model soups", ICML 2022), saved as a checkpoint that
``research/landmark_interpolate.py --tuned`` blends with the shipped weights.

``graft``: ``onto`` + lam x (run - control), every parameter and BatchNorm statistic: what a factor's run learned
beyond the same recipe without it (its "task vector", Ilharco et al., "Editing models with task arithmetic", ICLR
2023), added to other weights of the same lineage, e.g. a factor a fine-tune's shards lack. Recorded in the
checkpoint's ``interpolation`` (the card says it), for ``blendbench ship landmarks OUT.ckpt``.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

PLAIN = "runs/landmark_shards_plain"
# run -> (the --set overrides of its half of each batch, the realism_factors.py rows that show the factor)
RUNS = {
    "control": (["factors=", f"data_dir={PLAIN}"], ["plain"]),
    "texture": (["factors=texture", "data_dir={runs}/shards_texture"], ["texture"]),
    "light": (["factors=light", "data_dir={runs}/shards_light"], ["light"]),
    "background": (["factors=background", "data_dir={runs}/shards_background"], ["background"]),
    "occluders": (["factors=occluders", f"data_dir={PLAIN}"], ["occluders"]),
    "hair": (["factors=hair", f"data_dir={PLAIN}"], ["hair"]),
    "camera": (["factors=camera", f"data_dir={PLAIN}"], ["camera"]),
    "poses": (["factors=crop_out", "wide_poses=true", "data_dir={runs}/shards_wide"], ["wide poses", "crop_out, box crop"]),
    "shadows": (["factors=shadows", "data_dir={runs}/shards_shadows"], ["shadows"]),
    "lashes": (["factors=lashes", "data_dir={runs}/shards_lashes"], ["lashes"]),
}
START = "models/landmarks/weights/landmarks.pt"


def train_command(run: str, runs: Path, steps: int, plain: str, start: str = START) -> list[str]:
    sets = [s.format(runs=runs).replace(PLAIN, plain) for s in RUNS[run][0]]
    sets += [f"steps={steps}", "look=real", f"init={start}", "threads=1", "lr=5e-4", "p_tracked=0.7", "p_plain=0.5",
             f"plain_dir={plain}", "plain_shards=12", "eval_every=250", "ckpt_every=100", "shards=5"]
    return [sys.executable, "-m", "harness.cli", "train", "--model", "landmarks", "--out", str(runs / f"{run}.ckpt"),
            *[x for s in sets for x in ("--set", s)]]


def train(a) -> None:
    a.runs.mkdir(parents=True, exist_ok=True)
    names = a.only.split(",") if a.only else list(RUNS)
    unknown = sorted(set(names) - set(RUNS))
    if unknown:
        raise SystemExit(f"--only: unknown runs {unknown}; known {', '.join(RUNS)}")
    lanes = [names[0::2], names[1::2]]

    def lane(runs: list[str]) -> None:
        for r in runs:
            with open(a.runs / f"{r}.log", "w") as log:
                rc = subprocess.call(train_command(r, a.runs, a.steps, a.plain, a.start), stdout=log, stderr=subprocess.STDOUT)
            log_path = a.runs / f"{r}.log"
            print(f"{r}: done" if rc == 0 else f"{r}: failed (exit {rc}), see {log_path}", flush=True)

    with ThreadPoolExecutor(2) as pool:
        list(pool.map(lane, lanes))


def table(a) -> None:
    weights = [("start", a.start)] + [(r, str(a.runs / f"{r}.ckpt")) for r in RUNS if (a.runs / f"{r}.ckpt").is_file()]
    args = [x for lab, w in weights for x in ("--weights", w, "--label", lab)]
    a.out.parent.mkdir(parents=True, exist_ok=True)
    renders, photos = a.out.with_name(a.out.name + "_renders"), a.out.with_name(a.out.name + "_photos")
    subprocess.check_call([sys.executable, "research/realism_factors.py", *args, "--split", "val", "--n", str(a.n),
                           "--out", str(renders), *(["--cache", str(a.cache)] if a.cache else [])])
    subprocess.check_call([sys.executable, "research/photo_agreement.py", *args, "--out", str(photos),
                           *(["--mp-detector", str(a.mp_detector)] if a.mp_detector else [])])
    rows = {r["factor"]: r for r in json.loads(renders.with_suffix(".json").read_text())["rows"]}
    ph = json.loads(photos.with_suffix(".json").read_text())["summary"]

    def photo(lab: str, who: str | None = None) -> float:
        return ph[lab]["median_d146_by_photo"][who] if who else ph[lab]["median_d146_astronaut_hopper"]

    out, lines = [], ["| run | plain renders, val MNE % (vs control) | renders with its factor, val MNE %: control → run "
                      "| photos, median % IOD to MediaPipe (vs control) | grace_hopper | astronaut | photos: lips / eyes |",
                      "|---|---|---|---|---|---|---|"]
    ctl = "control"
    for lab, _ in weights:
        own = RUNS.get(lab, ([], []))[1] if lab not in ("start", ctl) else []
        rec = {"run": lab, "plain": rows["plain"][lab], "photos": photo(lab), "grace_hopper": photo(lab, "grace_hopper"),
               "astronaut": photo(lab, "astronaut"),
               **{f"photos_{g}": ph[lab][f"median_d146_{g}_astronaut_hopper"] for g in ("lips", "eyes")},
               "own": {f: {"control": rows[f][ctl], "run": rows[f][lab]} for f in own}}
        out.append(rec)
        dp = f" ({rec['plain'] - rows['plain'][ctl]:+.2f})" if lab != ctl else ""
        dq = f" ({rec['photos'] - photo(ctl):+.2f})" if lab != ctl else ""
        own_txt = "; ".join(f"{f}: {v['control']:.2f} → {v['run']:.2f} ({v['run'] - v['control']:+.2f})"
                            for f, v in rec["own"].items()) or "—"
        lines.append(f"| {lab} | {rec['plain']:.2f}{dp} | {own_txt} | {rec['photos']:.2f}{dq} | "
                     f"{rec['grace_hopper']:.2f} | {rec['astronaut']:.2f} | {rec['photos_lips']:.2f} / {rec['photos_eyes']:.2f} |")
    a.out.with_suffix(".json").write_text(json.dumps({"n": a.n, "split": "val", "runs": out}, indent=1))
    a.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def soup(a) -> None:
    import torch
    names = a.members.split(",") if a.members else [r for r in RUNS if (a.runs / f"{r}.ckpt").is_file()]
    cks = [torch.load(a.runs / f"{r}.ckpt", map_location="cpu", weights_only=False) for r in names]
    from models.training import average_weights
    mean = average_weights([c["model"] for c in cks], ints_from=0)
    out = {k: v for k, v in cks[0].items() if k not in ("optimizer", "opt")}
    out.update(model=mean, evals=[], wall_seconds=sum(c.get("wall_seconds", 0.0) for c in cks),
               soup={"members": [str(a.runs / f"{r}.ckpt") for r in names], "steps": [c.get("step") for c in cks],
                     "how": "uniform mean of the members' weights (research/factor_ablation.py soup)"})
    a.save.parent.mkdir(parents=True, exist_ok=True)
    torch.save(out, a.save)
    print(f"wrote {a.save}: the mean of {len(cks)} runs ({', '.join(names)})")


def graft(a) -> None:
    import hashlib

    import torch

    from models.training import average_weights
    onto = torch.load(a.onto, map_location="cpu", weights_only=False)
    run, ctl = (torch.load(a.runs / f"{r}.ckpt", map_location="cpu", weights_only=False) for r in (a.member, "control"))
    out = {k: v for k, v in onto.items() if k not in ("optimizer", "opt")}
    out["model"] = average_weights([onto["model"], run["model"], ctl["model"]], [1.0, a.lam, -a.lam], ints_from=0)
    var = [k for k in out["model"] if k.endswith("running_var")]
    bad = [k for k in var if (out["model"][k] <= 0).any()]
    if bad:
        raise SystemExit(f"graft: lam {a.lam:g} makes BatchNorm variances non-positive ({bad[0]}, ...); use a smaller lam")
    rec = {"lambda": a.lam, "run": str(a.runs / f"{a.member}.ckpt"), "control": str(a.runs / "control.ckpt"),
           "run_sha256": hashlib.sha256((a.runs / f"{a.member}.ckpt").read_bytes()).hexdigest(), "member": a.member}
    out["interpolation"] = {**(onto.get("interpolation") or {}), "graft": rec}
    a.save.parent.mkdir(parents=True, exist_ok=True)
    torch.save(out, a.save)
    print(f"wrote {a.save}: {a.onto} + {a.lam:g} x ({a.member} - control)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("train", "table", "soup", "graft"))
    ap.add_argument("--runs", type=Path, default=Path("runs/ablation"))
    ap.add_argument("--plain", default=PLAIN, help="the plain shards (the original run's seeds; rendered if missing)")
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--start", default=START, help="the weights every run starts from (the table's 'start' row)")
    ap.add_argument("--only", default="", help="train: comma-separated runs (default: all)")
    ap.add_argument("--n", type=int, default=64, help="validation renders per row")
    ap.add_argument("--cache", type=Path, help="keep the rendered validation sets here")
    ap.add_argument("--mp-detector", type=Path, help="MediaPipe face_detector.tflite (default: from the fetched bundle)")
    ap.add_argument("--out", type=Path, default=Path("reports/factor_ablation"))
    ap.add_argument("--members", default="", help="soup: comma-separated runs (default: every run there)")
    ap.add_argument("--save", type=Path, default=Path("runs/ablation/soup.ckpt"), help="soup, graft: where to write it")
    ap.add_argument("--onto", type=Path, help="graft: the weights the run's difference from the control is added to")
    ap.add_argument("--member", default="lashes", help="graft: the run")
    ap.add_argument("--lam", type=float, default=1.0, help="graft: the share of (run - control) added")
    a = ap.parse_args()
    {"train": train, "table": table, "soup": soup, "graft": graft}[a.what](a)


if __name__ == "__main__":
    main()
