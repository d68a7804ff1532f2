"""`blendbench run` on an mp4 it wrote from a synthetic sequence in which the face leaves and re-enters the frame.

    python research/video_demo.py [--out reports/video] [--detector auto|project|haar]

Runs ``blendbench video-data --kinds leave`` into a scratch folder, then ``blendbench run <mp4> --json`` (one
line per frame) and ``blendbench run <mp4> --overlay``; writes ``run_leave.txt`` (the text run's output),
``run_leave_frames.tsv`` (frame, face, source, lost, track, jawOpen, eyeBlinkLeft from the JSON lines) and
``leave_demo.png`` (overlay frames: detected, tracked, leaving, gone, re-detected).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SHOW = (0, 30, 40, 55, 80, 110)


def blendbench(*args) -> str:
    out = subprocess.run([sys.executable, "-m", "harness.cli", *args], cwd=ROOT, capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"blendbench {' '.join(args)} failed: {out.stderr.strip()}")
    return out.stdout


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "video")
    ap.add_argument("--detector", default="auto", help="blendbench run's --detector (default auto)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        blendbench("video-data", "--kinds", "leave", "--seeds", "0", "--out", tmp)
        mp4 = str(Path(tmp) / "leave-test0.mp4")
        det = ["--detector", args.detector]
        lines = blendbench("run", mp4, "--json", *det).strip().splitlines()
        overlay = str(Path(tmp) / "overlay.mp4")
        text = blendbench("run", mp4, "--overlay", overlay, *det)
        (args.out / "run_leave.txt").write_text(f"$ blendbench run leave-test0.mp4 --overlay overlay.mp4 "
                                                f"--detector {args.detector}\n{text}")
        rows = ["frame\tface\tsource\tlost\ttrack\tjawOpen\teyeBlinkLeft"]
        for line in lines:
            d = json.loads(line)
            bs = d.get("blendshapes", {})
            rows.append("\t".join(str(v) for v in (d["frame"], d["face"], d["source"], d.get("lost", False),
                                                   d.get("track", ""), bs.get("jawOpen", ""), bs.get("eyeBlinkLeft", ""))))
        (args.out / "run_leave_frames.tsv").write_text("\n".join(rows) + "\n")
        cap = cv2.VideoCapture(overlay)
        frames = []
        ok, f = cap.read()
        while ok:
            frames.append(f)
            ok, f = cap.read()
        cap.release()
        strip = np.hstack([cv2.resize(frames[i], (256, 256), interpolation=cv2.INTER_AREA) for i in SHOW])
        cv2.imwrite(str(args.out / "leave_demo.png"), strip)
    print(text)
    print(f"wrote {args.out}/run_leave.txt, run_leave_frames.tsv, leave_demo.png ({len(lines)} JSON lines)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
