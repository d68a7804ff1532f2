"""MediaPipe's own FaceLandmarker task, timed in its side environment (``harness.runtimes.MEDIAPIPE``).

Run as a script by that venv's interpreter (standard library, numpy and mediapipe only: nothing of the project is
importable there): ``python mediapipe_worker.py TASK_FILE``. It reads one JSON request a line on stdin and answers one
JSON line on stdout:

- ``{"mode": "image", "path": P, "runs": N}``: an IMAGE-mode landmarker (made once per process) on the picture, N
  timed ``detect`` calls -> ``{"ms": [...], "cpu_ms": [...], "faces": K, "box": [x0, y0, x1, y1] | null}`` (the first face's
  landmark extent, picture px);
- ``{"mode": "video", "path": P, "frames": N}``: a new VIDEO-mode landmarker, the picture as N frames 33 ms apart
  (``detect_for_video``: the detector on the first, the mesh tracked after) -> the same fields;
- ``{"mode": "quit"}``.

Every landmarker asks for one face, blendshapes and the facial transformation matrix (what ``blendbench run``
returns: landmarks, 52 scores, head rotation). ``ms``: wall time of each call; ``cpu_ms``: the CPU time the
process spent in it (all its threads: on a loaded machine the wall time is mostly waiting for a core). Errors answer ``{"error": "..."}``.
"""
from __future__ import annotations

import json
import sys
import time


def _landmarker(task: str, mode: str):
    from mediapipe.tasks.python import BaseOptions
    from mediapipe.tasks.python.vision import FaceLandmarker, FaceLandmarkerOptions, RunningMode
    opts = FaceLandmarkerOptions(base_options=BaseOptions(model_asset_path=task),
                                 running_mode=RunningMode.IMAGE if mode == "image" else RunningMode.VIDEO,
                                 num_faces=1, output_face_blendshapes=True,
                                 output_facial_transformation_matrixes=True)
    return FaceLandmarker.create_from_options(opts)


def _box(result, w: int, h: int):
    if not result.face_landmarks:
        return None
    xs = [p.x * w for p in result.face_landmarks[0]]
    ys = [p.y * h for p in result.face_landmarks[0]]
    return [round(min(xs), 1), round(min(ys), 1), round(max(xs), 1), round(max(ys), 1)]


def serve_task(task: str) -> None:
    import mediapipe as mp
    image_lm = None
    for line in sys.stdin:
        req = json.loads(line)
        try:
            if req["mode"] == "quit":
                break
            img = mp.Image.create_from_file(req["path"])
            times, cpu, result = [], [], None
            if req["mode"] == "image":
                image_lm = image_lm or _landmarker(task, "image")
                for _ in range(int(req["runs"])):
                    t0, c0 = time.perf_counter(), time.process_time()
                    result = image_lm.detect(img)
                    times.append((time.perf_counter() - t0) * 1e3)
                    cpu.append((time.process_time() - c0) * 1e3)
            else:
                with _landmarker(task, "video") as lm:
                    for i in range(int(req["frames"])):
                        t0, c0 = time.perf_counter(), time.process_time()
                        result = lm.detect_for_video(img, i * 33)
                        times.append((time.perf_counter() - t0) * 1e3)
                        cpu.append((time.process_time() - c0) * 1e3)
            out = {"ms": times, "cpu_ms": cpu, "faces": len(result.face_landmarks) if result else 0,
                   "box": _box(result, img.width, img.height) if result else None}
        except Exception as e:          # one line back, the server goes on
            out = {"error": f"{type(e).__name__}: {e}"}
        print(json.dumps(out), flush=True)


if __name__ == "__main__":
    serve_task(sys.argv[1])
