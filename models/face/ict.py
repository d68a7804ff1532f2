"""Raw ICT-FaceKit data: the archive, its vertex ranges and the face polygons as triangles."""
from __future__ import annotations

import json
from functools import lru_cache

import numpy as np

from models.errors import BadInput
from models.paths import data_dir

FACE_POLYS = range(0, 9230)            # polygons of the full face area
LEFT_EYEBALL = range(21451, 23021)     # sclera 21451-22220, iris 22221-23020
RIGHT_EYEBALL = range(23021, 24591)
LEFT_SCLERA, RIGHT_SCLERA = range(21451, 22221), range(23021, 23791)
LEFT_IRIS_VERTS, RIGHT_IRIS_VERTS = range(22221, 23021), range(23791, 24591)


@lru_cache(maxsize=1)
def load_ict() -> dict[str, np.ndarray]:
    path = data_dir() / "ict-facekit" / "ict_facekit.npz"
    try:
        with np.load(path) as z:
            d = {k: z[k] for k in ("neutral", "identity_modes", "expression_modes", "expression_names", "faces",
                                  "uv_faces", "uvs")}
    except (OSError, KeyError, ValueError) as e:
        raise BadInput(f"{path}: not a readable ICT-FaceKit archive ({e})") from None
    d["expression_names"] = np.asarray([str(s) for s in d["expression_names"]])
    return d


@lru_cache(maxsize=1)
def vertex_indices() -> dict:
    return json.loads((data_dir() / "ict-facekit" / "vertex_indices.json").read_text())


def triangles(polys: range = FACE_POLYS) -> np.ndarray:
    """Quads split into two triangles; ICT's triangles have -1 as 4th index."""
    f = load_ict()["faces"][polys.start:polys.stop]
    tri = [f[:, [0, 1, 2]]]
    quad = f[f[:, 3] >= 0]
    tri.append(quad[:, [0, 2, 3]])
    return np.concatenate(tri)


def boundary_edges(polys: range = FACE_POLYS) -> np.ndarray:
    """Edges used by exactly one polygon of the range: the rims of the eye and mouth openings and the outer border."""
    f = load_ict()["faces"][polys.start:polys.stop]
    edges = []
    for row in f:
        vs = [v for v in row if v >= 0]
        edges += [(vs[i], vs[(i + 1) % len(vs)]) for i in range(len(vs))]
    e = np.sort(np.asarray(edges), axis=1)
    uniq, count = np.unique(e, axis=0, return_counts=True)
    return uniq[count == 1]
