"""MediaPipe face topology: the 146-landmark subset, the 52 output names, regions, the canonical mesh."""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from models.paths import data_dir

N_MESH = 478
LEFT_EYE_OUTER, RIGHT_EYE_OUTER = 263, 33   # subject's left / right outer eye corner
LEFT_IRIS, RIGHT_IRIS = range(473, 478), range(468, 473)


def _mp(name: str):
    return json.loads((data_dir() / "mediapipe-face" / name).read_text())


@lru_cache(maxsize=1)
def blendshape_names() -> tuple[str, ...]:
    """The 52 outputs in MediaPipe's order: ``_neutral`` then 51 ARKit names."""
    names = tuple(_mp("blendshape_names.json")["names"])
    assert len(names) == 52
    return names


@lru_cache(maxsize=1)
def subset146() -> np.ndarray:
    """Indices into the 478 landmarks, in the order MediaPipe's blendshape model takes them."""
    idx = np.asarray(_mp("landmark_subset_146.json")["indices"], dtype=np.int64)
    assert idx.shape == (146,)
    return idx


@lru_cache(maxsize=1)
def connections() -> dict[str, list[tuple[int, int]]]:
    return {k: [tuple(e) for e in v] for k, v in _mp("face_mesh_connections.json").items()}


def _vertices(*names: str) -> set[int]:
    c = connections()
    return {i for n in names for e in c[n] for i in e}


@dataclass(frozen=True)
class Regions:
    """Index arrays into the 146-subset order."""
    lips: np.ndarray
    eyes: np.ndarray
    all: np.ndarray
    left_outer: int     # position of landmark 263 in the subset
    right_outer: int    # position of landmark 33


@lru_cache(maxsize=1)
def regions146() -> Regions:
    sub = subset146()
    lips = _vertices("FACEMESH_LIPS")
    eyes = _vertices("FACEMESH_LEFT_EYE", "FACEMESH_RIGHT_EYE") | set(range(468, 478))
    pos = {int(v): i for i, v in enumerate(sub)}
    return Regions(
        lips=np.array([i for i, v in enumerate(sub) if v in lips]),
        eyes=np.array([i for i, v in enumerate(sub) if v in eyes]),
        all=np.arange(len(sub)),
        left_outer=pos[LEFT_EYE_OUTER],
        right_outer=pos[RIGHT_EYE_OUTER],
    )


# (upper, lower) points facing each other across an opening (vertical twins on the canonical mesh): five along each
# eye's lids, seven along the inner lips. Their difference vector is the opening a blink or a parted mouth changes.
APERTURE_PAIRS = {
    "eyes": ((161, 163), (160, 144), (159, 145), (158, 153), (157, 154),
             (388, 390), (387, 373), (386, 374), (385, 380), (384, 381)),
    "lips": ((80, 88), (81, 178), (82, 87), (13, 14), (312, 317), (311, 402), (310, 318)),
}


@lru_cache(maxsize=1)
def regions478() -> Regions:
    lips = _vertices("FACEMESH_LIPS")
    eyes = _vertices("FACEMESH_LEFT_EYE", "FACEMESH_RIGHT_EYE") | set(range(468, 478))
    return Regions(np.array(sorted(lips)), np.array(sorted(eyes)), np.arange(N_MESH),
                   LEFT_EYE_OUTER, RIGHT_EYE_OUTER)


@lru_cache(maxsize=1)
def canonical_mesh() -> tuple[np.ndarray, np.ndarray]:
    """(478, 3) vertices in cm (+x subject's left, +y up) and (898, 3) 0-based triangles."""
    verts, tris = [], []
    for line in (data_dir() / "mediapipe-face" / "canonical_face_model_478.obj").read_text().splitlines():
        if line.startswith("v "):
            verts.append([float(t) for t in line.split()[1:4]])
        elif line.startswith("f "):
            tris.append([int(t.split("/")[0]) - 1 for t in line.split()[1:4]])
    return np.asarray(verts, np.float32), np.asarray(tris, np.int64)
