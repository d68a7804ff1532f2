"""``blendbench ship MODEL CKPT``: a training checkpoint -> the model's shipped weights + model card."""
from __future__ import annotations

import argparse
import importlib
import importlib.util
from pathlib import Path

from models.registry import MODEL_PACKAGES

# the model folders with a ship.py (a model whose weights are shipped with a card)
SHIPPABLE = [p for p in MODEL_PACKAGES if importlib.util.find_spec(f"models.{p}.ship") is not None]


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "ship", help="Turn a training checkpoint into shipped weights + model card (json + md).",
        description="Strips the checkpoint to weights + config + provenance (no optimizer state), measures the "
                    "model on held-out data with the checkpoint's own architecture and writes <model>.pt, "
                    "<model>.json (the metrics the tests read) and <model>.md (the model card) into --out, by "
                    "default the model's weights folder (models/<model>/weights/). The default sizes are the "
                    "shipped cards' (blendshapes: 2000 held-out faces, a few minutes; landmarks: 200 renders per "
                    "set).")
    p.add_argument("model", choices=SHIPPABLE, help="which model folder the checkpoint belongs to")
    p.add_argument("checkpoint", type=Path, help="training checkpoint (blendbench train --out)")
    p.add_argument("--out", type=Path, help="folder for the weights and card (default: models/<model>/weights/)")
    p.add_argument("--n", type=int, help="held-out samples per set (default: the shipped cards'; probes use at most N)")
    p.add_argument("--seed", type=int, default=0, help="held-out seed (default 0)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")


def run(args: argparse.Namespace) -> int:
    from models.errors import BadInput

    _check_checkpoint(args.checkpoint)
    if args.n is not None and args.n < 1:
        raise BadInput(f"--n {args.n}: must be at least 1")
    ship = importlib.import_module(f"models.{args.model}.ship")
    task = importlib.import_module(f"models.{args.model}.task")
    kw = {"n": args.n} if args.n is not None else {}
    try:
        ship.ship(args.checkpoint, args.out or task.WEIGHTS_DIR, seed=args.seed, threads=args.threads, **kw)
    except ValueError as e:      # a training checkpoint of another model
        raise BadInput(f"cannot ship as {args.model}: {e}") from None
    return 0


def _check_checkpoint(path: Path) -> None:
    """BadInput unless ``path`` is a training checkpoint (weights, config with the model's, step)."""
    import torch

    from models.errors import BadInput
    if not path.is_file():
        raise BadInput(f"{path}: checkpoint not found")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # zip/pickle errors of a corrupt or foreign file
        raise BadInput(f"{path}: not a readable torch checkpoint ({type(e).__name__})") from None
    if not isinstance(ck, dict) or any(k not in ck for k in ("model", "config", "step")) \
            or not isinstance(ck["config"], dict) or "model" not in ck["config"]:
        raise BadInput(f"{path}: not a training checkpoint (needs model, config with the model's config, step)")
