"""Place MediaPipe's 478 landmarks on the ICT head as (vertex triple, barycentric weights).

Route: similarity-align (Umeyama) MediaPipe's canonical mesh to ICT's neutral
on the 68 shared Multi-PIE points (jaw and nose sides weighted less), warp it
with a thin-plate spline on those pairs, then attach each point to ICT's face
surface:
- eye-contour points (FACEMESH_LEFT/RIGHT_EYE) snap to the lid margin: the
  vertex loop around ICT's eye opening that moves most with eyeBlink (the
  opening's own rim is tucked into the socket), upper-lid points to its part
  above the line through the eye corners, lower-lid points to the part below;
- lip points (inner and outer contour) project onto the upper or lower lip
  surface (above / below the mouth-corner line with the jaw open); ICT's
  mouth rim is the lips' inner back edge, curled into the mouth, so the
  visible contact line is on the surface, not the rim; the inner corners
  snap to the rim;
- everything else: closest point on the face triangles;
- the 10 iris points are ICT iris vertices (centre + 4 ring points) and
  follow the eyeball rotation of the face model.
Regenerate with ``python research/register_topology.py``.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.interpolate import RBFInterpolator

from models.face import ict
from models.face.geometry import closest_on_segments, closest_on_triangles, umeyama
from models.paths import data_dir
from models.face.topology import canonical_mesh, connections

OUT = Path(__file__).resolve().parent / "data" / "mediapipe_on_ict.npz"

# MediaPipe lid / lip contours (subject's left eye = FACEMESH_LEFT_EYE)
UPPER_LID_L = [398, 384, 385, 386, 387, 388, 466]
LOWER_LID_L = [382, 381, 380, 374, 373, 390, 249]
UPPER_LID_R = [173, 157, 158, 159, 160, 161, 246]
LOWER_LID_R = [155, 154, 153, 145, 144, 163, 7]
CORNERS_L, CORNERS_R = [362, 263], [133, 33]
INNER_UPPER_LIP = [191, 80, 81, 82, 13, 312, 311, 310, 415]
INNER_LOWER_LIP = [95, 88, 178, 87, 14, 317, 402, 318, 324]
INNER_CORNERS = [78, 308]
OUTER_UPPER_LIP = [185, 40, 39, 37, 0, 267, 269, 270, 409]
OUTER_LOWER_LIP = [146, 91, 181, 84, 17, 314, 405, 321, 375]
# MediaPipe's ring order relative to the iris centre: +x, +y, -x, -y (canonical axes)
RING_DIRS = [(1, 0), (0, 1), (-1, 0), (0, -1)]


def _displacement(name: str) -> np.ndarray:
    d = ict.load_ict()
    k = list(d["expression_names"]).index(name)
    return np.linalg.norm(d["expression_modes"][k], axis=1)


def _pairs():
    mp68 = json.loads((data_dir() / "mediapipe-face" / "multipie68_to_mediapipe.json").read_text())
    mp_idx = np.asarray(mp68["mediapipe_index_of_multipie68"])
    ict_idx = np.asarray(ict.vertex_indices()["idx_to_landmark_verts"])
    w = np.ones(68)
    w[0:17] = 0.25        # jaw: loose matches
    w[[31, 35]] = 0.25    # nose sides
    return mp_idx, ict_idx, w


def _iris_points(neutral: np.ndarray, iris: range, sclera: range):
    """Centre + ring vertex indices of one iris, in MediaPipe's order."""
    scl = neutral[sclera.start:sclera.stop]
    a = np.c_[2 * scl, np.ones(len(scl))]
    sol = np.linalg.lstsq(a, (scl ** 2).sum(1), rcond=None)[0]
    centre = sol[:3]
    verts = np.arange(iris.start, iris.stop)
    d = neutral[verts] - centre
    r = np.linalg.norm(d, axis=1)
    ang = np.degrees(np.arccos(np.clip(d[:, 2] / r, -1, 1)))
    disk = verts[(ang < 20) & (r > 1.45)]           # the iris disk, not the inner shell
    axis = neutral[disk].mean(0) - centre
    axis /= np.linalg.norm(axis)
    dd = neutral[disk] - centre
    off = dd - (dd @ axis)[:, None] * axis
    rad = np.linalg.norm(off, axis=1)
    centre_v = disk[rad.argmin()]
    ring_r = np.quantile(rad, 0.9)
    ring = []
    for dx, dy in RING_DIRS:
        want = np.array([dx, dy, 0.0]) * ring_r
        ring.append(disk[np.linalg.norm(off - want, axis=1).argmin()])
    return [centre_v] + ring


def _edges(polys: range = ict.FACE_POLYS) -> np.ndarray:
    f = ict.load_ict()["faces"][polys.start:polys.stop]
    e = []
    for k in range(4):
        a, b = f[:, k], f[:, (k + 1) % 4]
        ok = (a >= 0) & (b >= 0)
        e.append(np.stack([a[ok], b[ok]], 1))
    # triangles: close 3 -> 0
    tri = f[f[:, 3] < 0]
    e.append(np.stack([tri[:, 2], tri[:, 0]], 1))
    return np.unique(np.sort(np.concatenate(e), 1), axis=0)


def lid_edge_loop(rim: np.ndarray, near: np.ndarray, blink_disp: np.ndarray, max_ring: int = 6) -> np.ndarray:
    """Edges of the vertex ring around an eye opening that moves most with eyeBlink (the lid margin).

    ICT's eye opening rim is tucked into the socket behind the lid margin;
    the rings of vertices around it (0 = rim, 1 = its neighbours, ...) are
    scored by the mean blink displacement of their upper-lid half."""
    edges = _edges()
    ring = np.unique(rim[near[rim].all(1)])
    seen = set(ring.tolist())
    best, best_score = ring, -1.0
    for _ in range(max_ring):
        score = float(np.sort(blink_disp[ring])[-len(ring) // 3:].mean())
        if score > best_score:
            best, best_score = ring, score
        in_ring = np.isin(edges, ring)
        nxt = np.unique(edges[in_ring[:, 0] ^ in_ring[:, 1]])
        nxt = np.array([v for v in nxt if v not in seen and near[v]])
        if len(nxt) == 0:
            break
        seen.update(nxt.tolist())
        ring = nxt
    both = np.isin(edges, best).all(1)
    return edges[both]


def _snap_to_rim(points, rim_edges, neutral, keep):
    """Attach points to the rim segments whose both ends satisfy ``keep`` (a vertex mask)."""
    e = rim_edges[keep[rim_edges[:, 0]] & keep[rim_edges[:, 1]]]
    k, t, dist = closest_on_segments(points, neutral[e[:, 0]], neutral[e[:, 1]])
    verts = np.stack([e[k, 0], e[k, 1], e[k, 1]], 1)
    bary = np.stack([1 - t, t, np.zeros_like(t)], 1)
    return verts, bary, dist


def _upper_side(rim, near, mesh):
    """Vertex mask: rim vertices in ``near`` that lie above the line through the rim's corners."""
    rv = np.unique(rim[near[rim].all(1)])
    p = mesh[rv]
    a, b = p[p[:, 0].argmin()], p[p[:, 0].argmax()]
    y_line = a[1] + (p[:, 0] - a[0]) / (b[0] - a[0]) * (b[1] - a[1])
    mask = np.zeros(len(mesh), bool)
    mask[rv[p[:, 1] > y_line]] = True
    return mask


def _above_corner_line(rim, near, mesh):
    """Vertex mask over the whole mesh: above the line through the corners of the rim in ``near``."""
    rv = np.unique(rim[near[rim].all(1)])
    p = mesh[rv]
    a, b = p[p[:, 0].argmin()], p[p[:, 0].argmax()]
    y_line = a[1] + (mesh[:, 0] - a[0]) / (b[0] - a[0]) * (b[1] - a[1])
    return mesh[:, 1] > y_line


def _project(points, tris, neutral, keep_tri):
    t = tris[keep_tri]
    k, bary, dist = closest_on_triangles(points, neutral[t[:, 0]], neutral[t[:, 1]], neutral[t[:, 2]])
    return t[k], bary, dist


def register_topology() -> dict:
    d = ict.load_ict()
    neutral = d["neutral"].astype(np.float64)
    mp, _ = canonical_mesh()
    mp = mp.astype(np.float64)
    mp_idx, ict_idx, w = _pairs()

    s, r, t = umeyama(mp[mp_idx], neutral[ict_idx], w)
    aligned = (s * (r @ mp.T)).T + t
    iod = np.linalg.norm(neutral[ict_idx[36]] - neutral[ict_idx[45]])
    sim_res = np.linalg.norm(aligned[mp_idx] - neutral[ict_idx], axis=1) / iod * 100

    tps = RBFInterpolator(aligned[mp_idx], neutral[ict_idx] - aligned[mp_idx],
                          kernel="thin_plate_spline", smoothing=1e-3)
    warped = aligned[:468] + tps(aligned[:468])

    verts = np.zeros((478, 3), np.int64)
    bary = np.zeros((478, 3))
    method = np.array(["surface"] * 478, dtype=object)
    tris = ict.triangles()
    rim = ict.boundary_edges()

    jaw_mode = d["expression_modes"][list(d["expression_names"]).index("jawOpen")]
    open_mouth = neutral + jaw_mode
    near_eye_l = np.linalg.norm(neutral - neutral[ict_idx[42:48]].mean(0), axis=1) < 2.5
    near_eye_r = np.linalg.norm(neutral - neutral[ict_idx[36:42]].mean(0), axis=1) < 2.5
    near_mouth = np.linalg.norm(neutral - neutral[ict_idx[60:68]].mean(0), axis=1) < 3.5
    # upper vs lower rim: side of the line through the rim's two corners (extreme x),
    # the eyes as they are (open), the mouth with the jaw open
    lid_l = lid_edge_loop(rim, near_eye_l, _displacement("eyeBlink_L"))
    lid_r = lid_edge_loop(rim, near_eye_r, _displacement("eyeBlink_R"))
    upper_l, upper_r = _upper_side(lid_l, near_eye_l, neutral), _upper_side(lid_r, near_eye_r, neutral)

    groups = []
    for up, lo, cor, upper, near, loop in [(UPPER_LID_L, LOWER_LID_L, CORNERS_L, upper_l, near_eye_l, lid_l),
                                           (UPPER_LID_R, LOWER_LID_R, CORNERS_R, upper_r, near_eye_r, lid_r)]:
        groups += [(up, loop, near & upper, "lid margin (upper)"),
                   (lo, loop, near & ~upper, "lid margin (lower)"),
                   (cor, loop, near, "lid margin (corner)")]
    groups += [(INNER_CORNERS, rim, near_mouth, "lip rim (corner)")]
    snap_dist = {}
    for pts, loop, keep, label in groups:
        v, b, dist = _snap_to_rim(warped[pts], loop, neutral, keep)
        verts[pts], bary[pts], method[pts] = v, b, label
        snap_dist.update({p: x for p, x in zip(pts, dist)})

    done = {p for pts, _, _, _ in groups for p in pts}
    upper_lip = _above_corner_line(rim, near_mouth, open_mouth)
    tri_up, tri_lo = (near_mouth & upper_lip)[tris].all(1), (near_mouth & ~upper_lip)[tris].all(1)
    for pts, keep, label in [(OUTER_UPPER_LIP + INNER_UPPER_LIP, tri_up, "lip surface (upper)"),
                             (OUTER_LOWER_LIP + INNER_LOWER_LIP, tri_lo, "lip surface (lower)")]:
        v, b, dist = _project(warped[pts], tris, neutral, keep)
        verts[pts], bary[pts], method[pts] = v, b, label
        snap_dist.update({p: x for p, x in zip(pts, dist)})
        done |= set(pts)
    rest = [i for i in range(468) if i not in done]
    v, b, dist = _project(warped[rest], tris, neutral, np.ones(len(tris), bool))
    verts[rest], bary[rest] = v, b
    snap_dist.update({p: x for p, x in zip(rest, dist)})

    # iris: 468-472 subject's right, 473-477 subject's left
    for base, iris, sclera in [(468, ict.RIGHT_IRIS_VERTS, ict.RIGHT_SCLERA), (473, ict.LEFT_IRIS_VERTS, ict.LEFT_SCLERA)]:
        ids = _iris_points(neutral, iris, sclera)
        verts[base:base + 5] = np.asarray(ids)[:, None]
        bary[base:base + 5] = [1, 0, 0]
        method[base:base + 5] = "iris vertex"

    on_ict = (bary[:, :, None] * neutral[verts]).sum(1)
    move = np.linalg.norm(on_ict[:468] - warped, axis=1) / iod * 100
    stats = {
        "similarity_residual_pct_iod": {"mean": float(sim_res.mean()), "max": float(sim_res.max())},
        "warp_to_surface_pct_iod": {"mean": float(move.mean()), "max": float(move.max()),
                                    "argmax": int(move.argmax())},
        "methods": {m: int((method == m).sum()) for m in sorted(set(method))},
        "iod_cm": float(iod),
    }
    return {"vertices": verts, "bary": bary.astype(np.float32), "method": method.astype(str), "stats": stats}


def save(result: dict, path: Path = OUT) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, vertices=result["vertices"].astype(np.int32), bary=result["bary"],
                        method=result["method"], stats=json.dumps(result["stats"]))


def load(path: Path = OUT) -> tuple[np.ndarray, np.ndarray]:
    with np.load(path) as z:
        return z["vertices"].astype(np.int64), z["bary"].astype(np.float32)
