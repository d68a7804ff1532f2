"""Second opinion on unlabelled real photos: our landmarks against MediaPipe's released landmark model.

    python research/photo_agreement.py [--weights A.pt --weights B.pt ...] [--out reports/photo_agreement]

No labels anywhere: the photos are the unlabelled ones shipped inside installed packages (scikit-image's
astronaut and camera-man, matplotlib's grace_hopper), each also seen mirrored, rotated +-20 deg, at half
size, in grayscale and as a q25 JPEG (7 views each). For every view MediaPipe's own face detector
(``face_detector.tflite`` of the same ``face_landmarker.task``, BlazeFace short range) gives one box;
both landmark models get the same first crop from it (``harness.pipeline.Crop.from_box``, margin
``BOX_MARGIN``), then each its second pass on the tracked crop its own first pass defines (as
``blendbench run``). Agreement = mean distance of the 146 blendshape-input points (and of all 478),
ours vs MediaPipe's, / MediaPipe's outer-eye-corner distance, in %. MediaPipe is a second opinion, not
the truth: a low number says our model lands where a model trained on real faces does.

MediaPipe's models come from ``blendbench fetch-baselines`` (the face detector too, out of the same
bundle: ``harness.imports.baselines.detector_path``; or a face_detector.tflite given with ``--mp-detector``). Writes ``OUT.json``, ``OUT.md``
and one overlay per photo (``OUT_<photo>.png``: ours green, MediaPipe red).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

BOX_MARGIN = 2.0           # BlazeFace's boxes are tighter than our landmark-extent boxes (margin 1.8)
VIEWS = ("original", "mirrored", "rot+20", "rot-20", "half", "gray", "jpeg25")


def photos() -> dict[str, np.ndarray]:
    import matplotlib.cbook
    import skimage.data
    with matplotlib.cbook.get_sample_data("grace_hopper.jpg") as f:
        hopper = np.asarray(__import__("PIL.Image", fromlist=["Image"]).open(f).convert("RGB"))
    cam = skimage.data.camera()
    return {"astronaut": skimage.data.astronaut(), "grace_hopper": hopper, "camera": np.repeat(cam[..., None], 3, -1)}


def view(img: np.ndarray, kind: str) -> np.ndarray:
    if kind == "original":
        return img
    if kind == "mirrored":
        return np.ascontiguousarray(img[:, ::-1])
    if kind.startswith("rot"):
        h, w = img.shape[:2]
        m = cv2.getRotationMatrix2D((w / 2, h / 2), float(kind[3:]), 1.0)
        return cv2.warpAffine(img, m, (w, h), borderMode=cv2.BORDER_REFLECT101)
    if kind == "half":
        return cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)
    if kind == "gray":
        return np.repeat(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)[..., None], 3, -1)
    if kind == "jpeg25":
        ok, enc = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 25])
        return np.ascontiguousarray(cv2.imdecode(enc, cv2.IMREAD_COLOR)[..., ::-1])
    raise ValueError(kind)


class TFLite:
    def __init__(self, path: Path):
        from ai_edge_litert.interpreter import Interpreter
        self.it = Interpreter(str(path), num_threads=1)
        self.it.allocate_tensors()
        self.inp = self.it.get_input_details()[0]["index"]
        self.out = [d["index"] for d in self.it.get_output_details()]

    def __call__(self, x: np.ndarray) -> list[np.ndarray]:
        self.it.set_tensor(self.inp, np.ascontiguousarray(x, np.float32))
        self.it.invoke()
        return [self.it.get_tensor(i) for i in self.out]


def mp_detect(det: TFLite, img: np.ndarray):
    """MediaPipe BlazeFace short range: the best face box (x0, y0, x1, y1) in image pixels, or None."""
    from models.detector.anchors import anchors, nms
    h, w = img.shape[:2]
    s = max(h, w)
    sq = np.zeros((s, s, 3), np.uint8)
    sq[:h, :w] = img
    x = cv2.resize(sq, (128, 128), interpolation=cv2.INTER_AREA).astype(np.float32) / 127.5 - 1.0
    reg, cls = det(x[None])
    a = anchors()                                       # same 896-anchor layout and order as MediaPipe's
    score = 1 / (1 + np.exp(-np.clip(cls[0, :, 0].astype(np.float64), -100, 100)))
    c = a[:, :2] + reg[0, :, :2] / 128.0
    wh = reg[0, :, 2:4] / 128.0
    boxes = np.concatenate([c - wh / 2, c + wh / 2], 1) * s
    ok = score > 0.5
    if not ok.any():
        return None
    keep = nms(boxes[ok], score[ok], 0.3, 1)
    return tuple(float(v) for v in boxes[ok][keep[0]]), float(score[ok][keep[0]])


def face_views(det: TFLite, skip: tuple[str, ...] = ("camera",)):
    """(photo, view, image, MediaPipe's face box) of every view of the photos (but ``skip``'s) a face is found in;
    the camera-man, left out by default, is a profile both models fail on."""
    for name, img0 in photos().items():
        if name in skip:
            continue
        for kind in VIEWS:
            img = view(img0, kind)
            found = mp_detect(det, img)
            if found is not None:
                yield name, kind, img, found[0]


def two_passes(predict, img: np.ndarray, box) -> np.ndarray:
    """(478, 3) image-pixel landmarks: box crop, then the tracked crop the first pass defines."""
    return tracked_pass(predict, img, box)[0]


def tracked_pass(predict, img: np.ndarray, box):
    """``two_passes``' landmarks and the tracked crop they were read on."""
    from harness.pipeline import Crop, TrackedCrop, crop_input
    crop = Crop.from_box(box, BOX_MARGIN)
    first = crop.to_image(predict(crop_input(img, crop)))
    tracked = TrackedCrop.from_landmarks(first)
    return tracked.to_image(predict(crop_input(img, tracked))), tracked


def blendshape_points(predict, img: np.ndarray, box) -> np.ndarray:
    """The blendshape model's input from ``tracked_pass``: the 146 points, upright, in crop-sized numbers."""
    from harness.pipeline import upright_points
    from models.face.topology import subset146
    lm, crop = tracked_pass(predict, img, box)
    return upright_points(lm[subset146()], crop)


def point_distances(ours: np.ndarray, mp: np.ndarray) -> tuple[np.ndarray, float]:
    """(478,) 2D distance of each of our points to MediaPipe's, % of MediaPipe's IOD; and that IOD in px."""
    from models.face.topology import LEFT_EYE_OUTER, RIGHT_EYE_OUTER
    iod = float(np.linalg.norm(mp[LEFT_EYE_OUTER, :2] - mp[RIGHT_EYE_OUTER, :2]))
    return np.linalg.norm(ours[:, :2] - mp[:, :2], axis=1) / iod * 100, iod


def agreement(ours: np.ndarray, mp: np.ndarray) -> dict[str, float]:
    """Distances of our points to MediaPipe's: the 146 and 478 points by MediaPipe's IOD (its points 33 and 263),
    and ``nme51``, the 300-W NME of the 51 inner 68-point-map points by its outer eye corners (68-point 36, 45)."""
    from models.face.topology import regions146, subset146
    from models.landmarks.labelled import nme68, to68
    d, iod = point_distances(ours, mp)
    d146, reg = d[subset146()], regions146()
    return {"d146": float(d146.mean()), "d478": float(d.mean()), "iod_px": iod,
            "d146_lips": float(d146[reg.lips].mean()), "d146_eyes": float(d146[reg.eyes].mean()),
            "nme51": float(nme68(to68(ours)[None], to68(mp)[None])[0])}


def mediapipe_models(det_path: Path | None = None):
    """MediaPipe's face detector (``det_path``, default the fetched bundle's) and its landmark model as a
    function of a 256 x 256 crop -> (478, 3); exits with the reason when the baselines are not fetched."""
    from harness.imports.baselines import detector_path, locate
    base = locate()
    if not base.ok:
        raise SystemExit(f"MediaPipe baselines: {base.reason} (run blendbench fetch-baselines)")
    lm = TFLite(base.path("landmarks"))
    return TFLite(det_path or detector_path()), lambda x: lm(x)[0].reshape(478, 3)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", action="append", default=[], help="landmark weights to compare (default: shipped)")
    ap.add_argument("--label", action="append", default=[], help="a name per --weights")
    ap.add_argument("--mp-detector", type=Path, help="MediaPipe face_detector.tflite")
    ap.add_argument("--out", type=Path, default=Path("reports/photo_agreement"))
    ap.add_argument("--mirror", action="store_true",
                    help="also score each weights with mirror averaging (label '<label>+mirror')")
    a = ap.parse_args()
    import torch

    from models.landmarks.task import predict
    from models.registry import load_model
    torch.set_num_threads(1)
    det, mp = mediapipe_models(a.mp_detector)
    weights = a.weights or [None]
    labels = a.label or [Path(w).stem if w else "shipped" for w in weights]
    from models.landmarks.mirror import mirror_average
    models = {}
    for lab, w in zip(labels, weights):
        net = load_model("landmarks", w)
        models[lab] = lambda x, net=net: predict(net, x)[0]
        if a.mirror:
            models[lab + "+mirror"] = lambda x, net=net: mirror_average(lambda b: predict(net, b), x)[0]
    rows = []
    for name, img0 in photos().items():
        for kind in VIEWS:
            img = view(img0, kind)
            found = mp_detect(det, img)
            if found is None:
                rows.append({"photo": name, "view": kind, "box": None})
                continue
            box, s = found
            ref = two_passes(mp, img, box)
            row = {"photo": name, "view": kind, "box": [round(v, 1) for v in box], "mp_detector_score": s}
            for lab, m in models.items():
                ours = two_passes(m, img, box)
                row[lab] = agreement(ours, ref)
                if kind == "original":
                    row.setdefault("_ours", {})[lab] = ours
            row["_mp"] = ref
            rows.append(row)
            print(name, kind, {lab: round(row[lab]["d146"], 2) for lab in models}, flush=True)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    from harness.pipeline import save_png
    from harness.pipeline.overlay import _canvas
    for r in rows:
        if r.get("view") == "original" and "_mp" in r:
            img = photos()[r["photo"]]
            pics = []
            for lab in models:
                out, k = _canvas(img, 512)
                for pts, col in ((r["_mp"], (255, 40, 40)), (r["_ours"][lab], (40, 255, 40))):
                    for x, y, _ in pts:
                        cv2.circle(out, (int(round(x * k)), int(round(y * k))), 1, col, -1, cv2.LINE_AA)
                cv2.putText(out, f"{lab}: {r[lab]['d146']:.1f} % IOD", (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                            (255, 255, 255), 2, cv2.LINE_AA)
                pics.append(out)
            save_png(a.out.parent / f"{a.out.name}_{r['photo']}.png", np.concatenate(pics, 1))
    clean = [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]
    summary = {}
    for lab in models:
        d = [r[lab]["d146"] for r in clean if lab in r]
        # the camera-man is left out of the people's figure: MediaPipe's own mesh on his profile is a guess
        people = [r[lab]["d146"] for r in clean if lab in r and r["photo"] != "camera"]
        by_photo = {p: float(np.median([r[lab]["d146"] for r in clean if lab in r and r["photo"] == p]))
                    for p in dict.fromkeys(r["photo"] for r in clean if lab in r)}
        region = {f"median_d146_{g}_astronaut_hopper": float(np.median([r[lab][f"d146_{g}"] for r in clean
                                                                         if lab in r and r["photo"] != "camera"]))
                  for g in ("lips", "eyes")}
        nme51 = float(np.median([r[lab]["nme51"] for r in clean if lab in r and r["photo"] != "camera"]))
        summary[lab] = {"median_d146": float(np.median(d)), "median_d146_astronaut_hopper": float(np.median(people)),
                        **region, "median_nme51_astronaut_hopper": nme51,
                        "median_d146_by_photo": by_photo, "mean_d146": float(np.mean(d)), "max_d146": float(np.max(d)),
                        "median_d478": float(np.median([r[lab]["d478"] for r in clean if lab in r])), "views": len(d)}
    doc = {"box_margin": BOX_MARGIN, "views": VIEWS, "rows": clean, "summary": summary}
    a.out.with_suffix(".json").write_text(json.dumps(doc, indent=1))
    head = "| photo | view | " + " | ".join(f"{lab} (146 / 478, % IOD)" for lab in models) + " |"
    lines = [head, "|" + "---|" * (2 + len(models))]
    for r in clean:
        cells = [f"{r[lab]['d146']:.2f} / {r[lab]['d478']:.2f}" if lab in r else "no MediaPipe box" for lab in models]
        lines.append(f"| {r['photo']} | {r['view']} | " + " | ".join(cells) + " |")
    lines.append("| **median** | | " + " | ".join(f"**{summary[lab]['median_d146']:.2f} / {summary[lab]['median_d478']:.2f}**"
                                              for lab in models) + " |")
    a.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
