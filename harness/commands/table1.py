"""blendbench table1: the paper's Table 1 rows on our data, with the paper's numbers beside ours."""
from __future__ import annotations

import json
from pathlib import Path

from models.atomic import atomic_write
from models.paths import REPO_ROOT

ROW_TITLES = {
    "pairwise_diff": "Pairwise blendshape difference (upper bound)",
    "pairwise_diff_no_mouthClose": "  ... without mouthClose (implausible alone)",
    "neutral_baseline": "All-neutral prediction (baseline)",
    "offline_fit": "Offline registration (L-BFGS fit)",
    "offline_fit_identity_fitted": "Offline registration, identity fitted (nothing true handed)",
    "realtime_clean": "Real-time model, clean input",
    "realtime_noisy": "Real-time model, noisy input (~2.4 % MNE)",
    "landmark_model": "Landmark model on held-out renders (paper: face mesh model)",
    "realtime_from_landmark_model": "Real-time model fed by our landmark model (image -> coefficients)",
}


def register(sub):
    p = sub.add_parser("table1", help="The paper's Table 1 (MNE lips/eyes/avg) on our data, paper numbers beside ours.",
                       description="Computes the Table-1 rows from the shipped weights on held-out identities and "
                                   "writes reports/table1.md and reports/table1.json.")
    p.add_argument("--json", action="store_true", help="print one JSON object {'rows': {...}}")
    p.add_argument("--checkpoint", type=Path, help="blendshape checkpoint (default: the shipped weights)")
    p.add_argument("--n", type=int, default=2000, help="held-out samples for the real-time rows (default 2000)")
    p.add_argument("--n-fit", type=int, default=500, help="held-out samples for the offline fit (default 500)")
    p.add_argument("--seed", type=int, default=0, help="held-out seed (default 0)")
    p.add_argument("--n-images", type=int, default=100,
                   help="held-out renders for the landmark-model rows (default 100; 0 leaves them out)")
    p.add_argument("--out-dir", type=Path, default=REPO_ROOT / "reports", help="where table1.md/json go")


def to_markdown(res: dict) -> str:
    paper, given = res.get("paper", {}), res.get("given", {})
    lines = ["| row | handed of the truth | ours lips | ours eyes | ours avg | paper lips | paper eyes | paper avg |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    for key, row in res["rows"].items():
        p = paper.get(key, {})
        f = lambda d, k: f"{d[k]:.2f}" if k in d else "-"  # noqa: E731
        lines.append(f"| {ROW_TITLES.get(key, key)} | {given.get(key, '-')} | {f(row, 'lips')} | {f(row, 'eyes')} | "
                     f"{f(row, 'avg')} | {f(p, 'lips')} | {f(p, 'eyes')} | {f(p, 'avg')} |")
    if res.get("coef_mae"):
        lines += ["", "Coefficient MAE vs the true coefficients (mean over the 51 shapes; no identity or pose enters it):",
                  "", "| row | MAE |", "|---|---:|"]
        lines += [f"| {ROW_TITLES.get(k, k)} | {v:.4f} |" for k, v in res["coef_mae"].items()]
    return "\n".join(lines)


def run(args) -> int:
    import torch

    from models.blendshapes.evaluate import PAPER_TABLE1, table1
    from models.face.pairwise import pairwise_difference
    from models.registry import get_model

    torch.set_num_threads(2)
    ckpt = args.checkpoint or get_model("blendshapes").weights
    if ckpt is not None and Path(ckpt).is_file():
        res = table1(ckpt, n=args.n, n_fit=args.n_fit, seed=args.seed, n_images=args.n_images)
        note = (f"from {Path(ckpt).name}, {args.n} held-out samples (seed {args.seed}), fit on {args.n_fit}; "
                f"landmark rows on {args.n_images} held-out renders (clean, random looks)")
    else:
        res = {"rows": {"pairwise_diff": pairwise_difference(),
                        "pairwise_diff_no_mouthClose": pairwise_difference(exclude=("mouthClose",))},
               "paper": PAPER_TABLE1, "missing": f"{ckpt}: no blendshape weights; model rows omitted"}
        note = res["missing"]
    args.out_dir.mkdir(parents=True, exist_ok=True)
    md = f"# Table 1 (MNE %, ours on ICT-FaceKit synthetic data vs the paper)\n\n{note}\n\n" \
         f"Command: `blendbench table1`\n\n{to_markdown(res)}\n"
    for why in res.get("notes", {}).values():
        md += f"\nLandmark rows {why}\n"
    for name, text in (("table1.md", md), ("table1.json", json.dumps(res, indent=1))):
        atomic_write(args.out_dir / name, text)
    if args.json:
        print(json.dumps({"rows": res["rows"]}))
    else:
        print(md)
        if "fit_faces_per_s" in res:
            print(f"offline fit: {res['fit_faces_per_s']:.0f} faces/s; rotation error (clean) "
                  f"mean {res['rotation_deg']['mean']:.2f} deg")
    return 0
