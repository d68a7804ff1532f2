"""Which landmark passes a picture needs: the cost in landmark runs against the MNE of each way.

    python research/picture_passes.py [--split val|test] [--n 200] [--out reports/picture_passes_<split>]

A picture in ``blendbench run`` gets two landmark passes: the box crop, then the tracked crop that the first
pass's points define. Each pass is averaged with its mirror image's, so a picture costs 4 landmark runs. The ways
measured here, each on the box crops of held-out renders (``models.landmarks.task.make_eval_set(tracked=False)``),
clean and with the camera artefacts and crop jitter, ``--n`` renders each:

    both mirrored      4 runs   the default until now
    second mirrored    3 runs   the first pass only places the tracked crop, so it runs once
    one pass mirrored  2 runs   the box crop only, mirror averaged
    two plain passes   2 runs   no mirror

The rule, written before any of these figures was seen: the picture default becomes the way with the fewest
runs whose validation MNE (146-point subset, avg) is within 0.03 points of "both mirrored" on both sets. The
figure 0.03 is a fifth of what mirror averaging gained on these sets (0.13-0.15). Among ways with equally few
runs, the lower mean of the two sets wins. The choice is made on ``--split val``. ``--split test`` gives the
figures quoted for it.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

RULE_SLACK = 0.03         # MNE points (146-subset avg) a cheaper way may lose against "both mirrored"


def ways(model):
    from models.landmarks.mirror import mirror_average
    from models.landmarks.task import predict
    plain = lambda x: predict(model, x)  # noqa: E731
    mirrored = lambda x: mirror_average(plain, x)  # noqa: E731
    return {"both mirrored": (4, mirrored, mirrored), "second mirrored": (3, plain, mirrored),
            "one pass mirrored": (2, mirrored, None), "two plain passes": (2, plain, plain)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", choices=("val", "test"), default="val")
    ap.add_argument("--n", type=int, default=200, help="renders per set")
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    import torch

    from models.landmarks.task import make_eval_set, score
    from models.landmarks.tracking import two_pass
    from models.registry import load_model
    torch.set_num_threads(2)
    model = load_model("landmarks")
    t0, rows = time.time(), {}
    for noisy in (False, True):
        box = make_eval_set(a.n, 0, noisy, tracked=False, split=a.split)
        images = box.inputs["image"]
        name = "camera artefacts + crop jitter" if noisy else "clean"
        for way, (runs, first_run, second_run) in ways(model).items():
            final = first_run(images) if second_run is None else two_pass(first_run, images, second_run)[0]
            rows.setdefault(way, {"runs": runs})[name] = score({"landmarks": final}, box)["avg"]
            print(f"{name:<32} {way:<18} {rows[way][name]:.3f}", flush=True)
    sets = ("clean", "camera artefacts + crop jitter")
    base = rows["both mirrored"]
    within = {w: all(r[s] - base[s] <= RULE_SLACK for s in sets) for w, r in rows.items()}
    fewest = min(r["runs"] for w, r in rows.items() if within[w])
    pick = min((w for w, r in rows.items() if within[w] and r["runs"] == fewest),
               key=lambda w: sum(rows[w][s] for s in sets))
    out = a.out or Path(f"reports/picture_passes_{a.split}")
    out.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"Landmark passes of a picture, {a.split} split, {a.n} box crops a set (146-subset MNE %, avg; "
             f"`python research/picture_passes.py --split {a.split}`)", "",
             "| way | landmark runs | clean | camera artefacts + crop jitter | within 0.03 of both mirrored |",
             "|---|---:|---:|---:|---|"]
    lines += [f"| {w} | {r['runs']} | {r[sets[0]]:.3f} | {r[sets[1]]:.3f} | {'yes' if within[w] else 'no'} |"
              for w, r in rows.items()]
    lines += ["", f"The rule picks: {pick}"]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    out.with_suffix(".json").write_text(json.dumps({"split": a.split, "n": a.n, "rows": rows, "pick": pick,
                                                    "seconds": round(time.time() - t0, 1)}, indent=1))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
