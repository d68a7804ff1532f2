"""Weights between the shipped landmark model and a fine-tune of it, scored on VALIDATION renders.

    python research/landmark_interpolate.py --base models/landmarks/weights/landmarks.pt \
        --tuned runs/landmarks_mix.ckpt [--alphas 0,0.25,0.5,0.75,1] [--n 64] [--json OUT.json] \
        [--save ALPHA OUT.ckpt]

Each alpha gives the weights (1 - alpha) x base + alpha x tuned (every parameter and BatchNorm statistic;
both runs start from the same weights, so they stay in one basin: Wortsman et al., "Robust fine-tuning of
zero-shot models", CVPR 2022). Each is scored on three validation sets (their own seeds, never the test
split's): the plain look on tracked crops (the card's domain), all realism factors with the camera artefacts,
and the wide poses. ``--save ALPHA OUT.ckpt`` writes the tuned checkpoint with the weights of that alpha (the
optimizer state dropped, ``interpolation`` recorded), for ``blendbench ship landmarks OUT.ckpt``.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def blend(base: dict, tuned: dict, alpha: float) -> dict:
    """(1 - alpha) x base + alpha x tuned per tensor; integer tensors (BatchNorm's batch counter) from tuned."""
    from models.training import average_weights
    return average_weights([base, tuned], [1.0 - alpha, alpha])


def val_sets(n: int, split: str = "val") -> dict:
    """(images, landmarks) of the three sets, tracked crops; ``split="test"``: the same sets on the test seeds."""
    from models.landmarks.appearance import LookConfig
    from models.landmarks.task import EVAL_SEED_OFFSET, VAL_SEED_OFFSET, render_set
    from models.landmarks.train import wide_engine
    wide = wide_engine()
    kinds = {"plain, clean": dict(augment=False),
             "all realism factors": dict(augment=True, look=LookConfig.preset("real")),
             "wide poses": dict(augment=True, engine=wide)}
    seed = VAL_SEED_OFFSET if split == "val" else EVAL_SEED_OFFSET
    return {name: render_set(n, seed, tracked=True, **kw) for name, kw in kinds.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path, default=Path("models/landmarks/weights/landmarks.pt"))
    ap.add_argument("--tuned", type=Path, required=True, help="fine-tune checkpoint (or shipped-form weights)")
    ap.add_argument("--alphas", default="0,0.25,0.5,0.75,1")
    ap.add_argument("--n", type=int, default=64, help="validation renders per set")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--save", nargs=2, metavar=("ALPHA", "OUT"))
    ap.add_argument("--rule", default="", help="how ALPHA was chosen (recorded in the checkpoint and the card)")
    a = ap.parse_args()
    import torch

    from models.landmarks.network import LandmarkConfig, LandmarkNet
    from models.landmarks.task import predict, score
    from models.registry import EvalSet
    torch.set_num_threads(2)
    base = torch.load(a.base, map_location="cpu", weights_only=False)
    tuned = torch.load(a.tuned, map_location="cpu", weights_only=False)
    if a.save:
        alpha, out = float(a.save[0]), Path(a.save[1])
        ck = {k: v for k, v in tuned.items() if k not in ("optimizer", "opt")}
        ck["model"] = blend(base["model"], tuned["model"], alpha)
        import hashlib
        ck["interpolation"] = {"alpha": alpha, "base": str(a.base), "tuned": str(a.tuned), "tuned_step": tuned.get("step"),
                               "base_sha256": hashlib.sha256(a.base.read_bytes()).hexdigest(), "rule": a.rule}
        torch.save(ck, out)
        print(f"wrote {out}: alpha {alpha:g} between {a.base} and {a.tuned} (step {tuned.get('step')})")
        return
    sets = val_sets(a.n)
    rows = []
    print("| alpha | " + " | ".join(sets) + " |\n|---:|" + "---:|" * len(sets))
    for alpha in (float(x) for x in a.alphas.split(",")):
        model = LandmarkNet(LandmarkConfig.from_dict(tuned["config"]["model"]))
        model.load_state_dict(blend(base["model"], tuned["model"], alpha))
        model.eval()
        row = {"alpha": alpha}
        for name, (imgs, lms) in sets.items():
            es = EvalSet(inputs={"image": imgs}, extra={"landmarks": lms})
            row[name] = score({"landmarks": predict(model, imgs)}, es)["avg"]
        rows.append(row)
        print(f"| {alpha:g} | " + " | ".join(f"{row[s]:.2f}" for s in sets) + " |", flush=True)
    if a.json:
        a.json.write_text(json.dumps({"base": str(a.base), "tuned": str(a.tuned), "tuned_step": tuned.get("step"),
                                      "n": a.n, "split": "val", "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
