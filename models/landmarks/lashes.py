"""Eyelashes for the renderer (``Appearance.lashes``, an RGB colour; None draws none).

ICT's lash strips (12 of 114 vertices, 3 per lid, upper lids first, per eye; they follow the blinks) are
blended over the head after it is drawn (depth-tested, not written): colour over, coverage added. Their opacity
fades from the root (within ``LASH_ROOT_CM`` of the eyelid's skin) to the tip; the lower lids' is a quarter of
the upper ones'.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from models.face import ict
from models.face.face_model import face_model
from models.landmarks import shaders

LASH_VERTS = range(25351, 26719)
STRIP = 114                       # vertices per strip
LASH_ROOT_CM = 0.35               # a lash vertex this close to the eyelid's skin is at its root
LOWER_LID = 0.25                  # the lower lashes' opacity, relative to the upper ones'


@dataclass(frozen=True)
class LashMesh:
    triangles: np.ndarray         # (T, 3) int32 into the lash vertices
    basis: torch.Tensor           # (154, L * 3) [neutral; identity; ICT expression] rows of the lash vertices
    weight: np.ndarray            # (L,) opacity factor: 1 at a lash's root, 0 at its tip (lower lids x LOWER_LID)


def lash_mesh(skin: np.ndarray) -> LashMesh:
    """The lash strips' triangles, modes and opacity factors; ``skin``: (S, 3) the neutral head's skin vertices
    (the roots are the lash vertices nearest to them)."""
    from scipy.spatial import cKDTree
    d = ict.load_ict()
    lo, hi = LASH_VERTS.start, LASH_VERTS.stop
    faces = d["faces"]
    tris = []
    for q in faces[((faces >= lo) | (faces < 0)).all(1) & (faces[:, 0] >= lo)]:
        q = q[q >= 0] - lo
        tris += [(q[0], q[i], q[i + 1]) for i in range(1, len(q) - 1)]
    dist = cKDTree(skin).query(d["neutral"][lo:hi].astype(np.float64))[0]
    strip = np.arange(hi - lo) // STRIP
    weight = np.zeros(hi - lo, np.float32)
    for k in range(strip.max() + 1):
        m = strip == k
        t = np.clip((dist[m] - LASH_ROOT_CM) / max(dist[m].max() - LASH_ROOT_CM, 1e-6), 0, 1)
        weight[m] = (1 - t) ** 0.7 * (1.0 if k % 6 < 3 else LOWER_LID)
    modes = np.concatenate([d["neutral"][None, lo:hi], d["identity_modes"][:, lo:hi], d["expression_modes"][:, lo:hi]])
    return LashMesh(np.array(tris, np.int32), torch.from_numpy(modes.reshape(len(modes), -1).astype(np.float32)),
                    weight)


def lash_vertices(mesh: LashMesh, identity: torch.Tensor, coeffs: torch.Tensor) -> torch.Tensor:
    """(B, L, 3) posed-expression eyelash vertices (head coordinates, cm)."""
    w = face_model().weights(torch.as_tensor(identity, dtype=torch.float32).reshape(-1, 100),
                             torch.as_tensor(coeffs, dtype=torch.float32).reshape(-1, 52))
    return (w @ mesh.basis).reshape(len(w), -1, 3)


class Lashes:
    """The eyelash pass of one :class:`models.landmarks.renderer.Renderer`."""

    def __init__(self, renderer):
        self.r = renderer
        self.mesh = mesh = lash_mesh(renderer.mesh.neutral[renderer.skin > 0])
        ctx = renderer.ctx
        self.prog = ctx.program(vertex_shader=shaders.VERT, fragment_shader=shaders.FRAG_LASH)
        for k in ("fx", "fy", "near", "far"):
            self.prog[k].value = renderer.prog[k].value
        self.vbo = ctx.buffer(reserve=len(mesh.weight) * 13 * 4, dynamic=True)
        ibo = ctx.buffer(mesh.triangles.astype(np.int32).tobytes())
        self.vao = ctx.vertex_array(self.prog, [(self.vbo, "3f 3f 3f 4x 3f", "in_pos", "in_nrm", "in_col", "in_tex")],
                                    index_buffer=ibo, index_element_size=4)

    def draw(self, identity, coeffs, rotation, translation, appearance, lit_by) -> None:
        """Blend the lashes into the renderer's MSAA buffer, lit as ``lit_by`` (the head's program) is."""
        import moderngl
        mesh = self.mesh
        pc = self.r.to_camera(lash_vertices(mesh, identity, coeffs)[0], rotation, translation)
        tri = mesh.triangles
        fn = np.cross(pc[tri[:, 1]] - pc[tri[:, 0]], pc[tri[:, 2]] - pc[tri[:, 0]])
        vn = np.zeros_like(pc)
        for k in range(3):
            np.add.at(vn, tri[:, k], fn)
        buf = np.zeros((len(pc), 13), np.float32)
        buf[:, 0:3] = pc
        buf[:, 3:6] = vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
        buf[:, 6:9] = np.asarray(appearance.lashes, np.float32)
        buf[:, 12] = np.clip(appearance.lash_alpha * mesh.weight, 0, 1)
        self.vbo.write(buf)
        for k in ("light_dir", "light_col", "ambient"):
            self.prog[k].value = lit_by[k].value
        ctx = self.r.ctx
        ctx.enable(moderngl.DEPTH_TEST | moderngl.BLEND)
        ctx.disable(moderngl.CULL_FACE)
        ctx.blend_func = moderngl.SRC_ALPHA, moderngl.ONE_MINUS_SRC_ALPHA, moderngl.ONE, moderngl.ONE_MINUS_SRC_ALPHA
        self.r.msaa.depth_mask = False
        self.vao.render(moderngl.TRIANGLES)
        self.r.msaa.depth_mask = True
        ctx.disable(moderngl.BLEND)
