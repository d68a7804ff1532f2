"""blendbench train: train the blendshape model on streamed synthetic samples."""
from __future__ import annotations

from pathlib import Path


def register(sub):
    p = sub.add_parser("train", help="Train the blendshape model on streamed synthetic samples.",
                       description="Streams fresh samples from the data engine (seeded), with landmark-noise "
                                   "augmentation; AdamW with cosine lr; checkpoints every --ckpt-every steps and "
                                   "resumes from --out if it exists. Overrides: --set key=value (e.g. steps=3000, "
                                   "batch=512, lr=1e-3, noise_max=1.25, max_minutes=80, model.blocks=4).")
    p.add_argument("--model", default="blendshapes", choices=["blendshapes", "landmarks", "landmarks-v2", "detector"],
                   help="which model (default blendshapes; landmarks trains on cached renders, models/landmarks/train.py; "
                        "landmarks-v2 the v2 network on the realism mixture from the start, models/landmarks/train_v2.py; "
                        "detector on heads from those renders pasted onto pictures, models/detector/train.py)")
    p.add_argument("--out", type=Path, default=None, help="checkpoint path (default runs/<model>.ckpt)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    p.add_argument("--no-resume", action="store_true", help="start fresh even if --out exists")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--ship", type=Path, help="after training, write slim weights here (e.g. models/blendshapes/weights/blendshapes.pt)")


def run(args) -> int:
    from models.errors import BadInput
    if args.model == "landmarks":
        from models.landmarks.train import LandmarkTrainConfig as TrainConfig
        from models.landmarks.train import SHIPPED_FIELDS, train
    elif args.model == "landmarks-v2":
        from models.landmarks.train import SHIPPED_FIELDS, train
        from models.landmarks.train_v2 import LandmarkV2TrainConfig as TrainConfig
    elif args.model == "detector":
        from models.detector.train import DetectorTrainConfig as TrainConfig
        from models.detector.train import SHIPPED_FIELDS, train
    else:
        from models.blendshapes.train import SHIPPED_FIELDS, TrainConfig, train
    from models.training import export_weights

    overrides = {}
    for kv in args.set:
        if "=" not in kv:
            raise BadInput(f"--set {kv!r}: expected KEY=VALUE")
        k, v = kv.split("=", 1)
        overrides[k.strip()] = v.strip()
    cfg = TrainConfig.from_overrides(overrides)
    args.out = args.out or Path(f"runs/{args.model}.ckpt")
    res = train(cfg, args.out, resume=not args.no_resume, progress=not args.no_progress)
    print(f"done: step {res['step']}, {res['wall_seconds'] / 60:.1f} min; last losses {res['last']}")
    if args.ship:
        export_weights(args.out, args.ship, keep=SHIPPED_FIELDS)
        print(f"shipped weights: {args.ship}")
    return 0
