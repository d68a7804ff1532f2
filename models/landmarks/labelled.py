"""Labelled face images for the landmark task: read them, crop them, score NME the 300-W way.

A folder of images (``.png``, ``.jpg``, ``.jpeg``), each with a label file of the same stem:

* ``<stem>.pts``: iBUG 68 points, the 300-W format::

      version: 1
      n_points: 68
      {
      x y            (68 lines, 1-based pixel coordinates as 300-W writes them)
      }

* ``<stem>.json``: ``{"landmarks": [[x, y] or [x, y, z], ... 478 of them]}`` in MediaPipe's order, 0-based
  pixel-corner coordinates (what ``blendbench run IMAGE --json`` prints).

Each image is cropped as the pipeline crops a tracked face (``models.landmarks.tracking.align_matrix``:
eyes level, face centred and scaled) from its own labels; 68-point labels first place MediaPipe's
canonical mesh on them (a similarity fit on the 68 shared points). The score is the 300-W NME: mean
distance over the 51 inner points (68-point indices 17-67: brows, nose, eyes, mouth; no jaw line) divided
by the outer-eye-corner distance (points 36 and 45), in %; predictions and 478-point labels are taken to
68 points through ``multipie68_to_mediapipe.json`` (the nearest MediaPipe landmark of each; the nose
sides 31 and 35 match it only to about 10 % of the eye distance, which sets a floor under the NME).
"""
from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np

from models.errors import BadInput
from models.paths import data_dir
from models.registry import EvalSet

IMAGE_EXTS = (".png", ".jpg", ".jpeg")
INNER = np.arange(17, 68)
EYE_OUTER = (36, 45)            # subject's right and left outer eye corners (0-based iBUG)
MAX_IMAGES = 2000


@lru_cache(maxsize=1)
def mediapipe_of_68() -> np.ndarray:
    doc = json.loads((data_dir() / "mediapipe-face" / "multipie68_to_mediapipe.json").read_text())
    return np.asarray(doc["mediapipe_index_of_multipie68"], np.int64)


def read_pts(path: Path) -> np.ndarray:
    """(68, 2) 0-based pixel-corner coordinates of an iBUG ``.pts`` file."""
    try:
        lines = [ln.strip() for ln in Path(path).read_text().splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as e:
        raise BadInput(f"{path}: cannot read the .pts file ({type(e).__name__})") from None
    try:
        n = int(next(ln for ln in lines if ln.startswith("n_points")).split(":")[1])
        body = lines[lines.index("{") + 1: lines.index("}")]
        pts = np.array([[float(v) for v in ln.split()[:2]] for ln in body], np.float64)
    except (StopIteration, ValueError, IndexError):
        raise BadInput(f"{path}: not an iBUG .pts file (needs n_points: 68 and 68 'x y' lines between {{ and }})") \
            from None
    if n != 68 or pts.shape != (68, 2) or not np.isfinite(pts).all():
        raise BadInput(f"{path}: needs 68 finite points, has {len(pts)} (n_points: {n})")
    return pts - 0.5          # 1-based pixel centres -> 0-based pixel corners


def write_pts(path: Path, pts68: np.ndarray) -> None:
    rows = "\n".join(f"{x + 0.5:.3f} {y + 0.5:.3f}" for x, y in np.asarray(pts68)[:, :2])
    Path(path).write_text(f"version: 1\nn_points: 68\n{{\n{rows}\n}}\n")


def read_json478(path: Path) -> np.ndarray:
    try:
        lm = np.asarray(json.loads(Path(path).read_text())["landmarks"], np.float64)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError):
        raise BadInput(f"{path}: not a landmark JSON ({{\"landmarks\": [[x, y(, z)] x 478]}})") from None
    if lm.ndim != 2 or lm.shape[0] != 478 or lm.shape[1] not in (2, 3) or not np.isfinite(lm).all():
        raise BadInput(f"{path}: 'landmarks' must be 478 finite [x, y] or [x, y, z] points, got shape {lm.shape}")
    return lm[:, :2]


def to68(lm478: np.ndarray) -> np.ndarray:
    return np.asarray(lm478)[..., mediapipe_of_68(), :2]


def mesh_on_68(pts68: np.ndarray) -> np.ndarray:
    """(478, 2): MediaPipe's canonical mesh placed on 68 labelled points by a least-squares similarity."""
    from models.face.topology import canonical_mesh
    verts, _ = canonical_mesh()
    src = verts[:, :2].astype(np.float64) * np.array([1.0, -1.0])        # +y up (cm) -> image y down
    a, b = src[mediapipe_of_68()], np.asarray(pts68, np.float64)
    ma, mb = a.mean(0), b.mean(0)
    za, zb = (a - ma) @ np.array([1, 1j]), (b - mb) @ np.array([1, 1j])    # complex numbers: z -> s z
    s = (np.conj(za) @ zb) / (np.conj(za) @ za)
    z = (src - ma) @ np.array([1, 1j]) * s
    return np.stack([z.real, z.imag], 1) + mb


def nme68(pred68: np.ndarray, true68: np.ndarray) -> np.ndarray:
    """Per-image NME (%) over the 51 inner points, by the outer-eye-corner distance. Pure."""
    d = np.linalg.norm(pred68[:, INNER] - true68[:, INNER], axis=-1).mean(1)
    iod = np.linalg.norm(true68[:, EYE_OUTER[0]] - true68[:, EYE_OUTER[1]], axis=-1)
    return 100.0 * d / iod


def _crop(img: np.ndarray, m: np.ndarray, size: int) -> np.ndarray:
    import cv2
    half = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])
    mc = (np.linalg.inv(half) @ np.vstack([m, [0, 0, 1]]) @ half)[:2]
    scale = float(np.sqrt(abs(np.linalg.det(m[:, :2]))))
    if scale < 0.5:       # shrink by a whole factor first (box filter), so the bilinear warp does not alias
        f = int(1 / scale)
        img = cv2.resize(img, (max(1, img.shape[1] // f), max(1, img.shape[0] // f)), interpolation=cv2.INTER_AREA)
        mc = mc @ np.diag([f, f, 1.0])
    return cv2.warpAffine(img, mc, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def load_dir(folder: str | Path, size: int = 256) -> EvalSet:
    """The labelled set of ``folder``: ``inputs["image"]`` (N, 256, 256, 3) float32 crops in [0, 1];
    ``extra``: ``truth68`` (N, 68, 2) image pixels, ``matrices`` (N, 2, 3) image -> crop, ``names``, ``formats``."""
    import cv2

    from models.landmarks.tracking import align_matrix
    folder = Path(folder)
    if not folder.is_dir():
        raise BadInput(f"--eval-images {folder}: not a folder")
    images = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTS)
    if not images:
        raise BadInput(f"--eval-images {folder}: no .png/.jpg images")
    if len(images) > MAX_IMAGES:
        raise BadInput(f"--eval-images {folder}: {len(images)} images, at most {MAX_IMAGES}")
    crops, truths, mats, names, formats = [], [], [], [], []
    for p in images:
        pts, js = p.with_suffix(".pts"), p.with_suffix(".json")
        if pts.is_file():
            t68, mesh, fmt = read_pts(pts), None, "pts68"
            mesh = mesh_on_68(t68)
        elif js.is_file():
            mesh = read_json478(js)
            t68, fmt = to68(mesh), "json478"
        else:
            raise BadInput(f"{p}: no label file ({pts.name} or {js.name})")
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise BadInput(f"{p}: not a readable image")
        m = align_matrix(mesh, size=size)
        crops.append(_crop(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), m, size).astype(np.float32) / 255.0)
        truths.append(t68)
        mats.append(m)
        names.append(p.name)
        formats.append(fmt)
    return EvalSet(inputs={"image": np.stack(crops)},
                   extra={"truth68": np.stack(truths), "matrices": np.stack(mats), "names": names,
                          "formats": formats, "source": str(folder)})


def score(outputs: dict[str, np.ndarray], es: EvalSet) -> dict:
    """``{"nme", "nme_median", "n", "per_image": {name: nme}}`` of predicted (N, 478, 3) crop-pixel landmarks."""
    from models.landmarks.tracking import invert, map_points
    pred = np.asarray(outputs["landmarks"], np.float64).reshape(len(es), 478, 3)
    back = np.stack([map_points(p, invert(m))[:, :2] for p, m in zip(pred, es.extra["matrices"])])
    per = nme68(to68(back), es.extra["truth68"])
    return {"nme": float(per.mean()), "nme_median": float(np.median(per)), "n": int(len(per)),
            "per_image": dict(zip(es.extra["names"], np.round(per, 4).tolist()))}


def write_fixture(folder: str | Path, n: int = 8, seed: int = 0, size: int = 256, every_other_json: bool = True) -> Path:
    """A small labelled set made from held-out renders: PNG frames with their true landmarks written as
    .pts (68 points) and, for every other image, as a 478-point .json instead."""
    import cv2

    from models.face.data_engine import shared_engine
    from models.landmarks.appearance import render_samples
    from models.landmarks.task import EVAL_SEED_OFFSET, default_renderer
    import torch
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    g = torch.Generator().manual_seed(seed + 7 * EVAL_SEED_OFFSET)
    batch = shared_engine().sample(n, g, full=True)
    imgs, lms = render_samples(default_renderer(), batch, np.random.default_rng(seed), augment=False)
    for i, (im, lm) in enumerate(zip(imgs, lms)):
        stem = folder / f"render_{seed:03d}_{i:03d}"
        cv2.imwrite(str(stem.with_suffix(".png")), cv2.cvtColor(im, cv2.COLOR_RGB2BGR))
        if every_other_json and i % 2:
            stem.with_suffix(".json").write_text(json.dumps({"landmarks": np.round(lm, 3).tolist()}))
        else:
            write_pts(stem.with_suffix(".pts"), to68(lm))
    return folder
