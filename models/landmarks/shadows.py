"""Cast shadows and environment occlusion for the renderer (``Appearance.shadow`` / ``occlusion`` > 0).

The key light casts shadows through a shadow map: an orthographic depth pass from the light (``light_coords``),
looked up per pixel with percentage-closer filtering over ``shadow_soft`` texels (1: a hard edge; more: a
penumbra). An environment light is occluded per vertex: depth passes from ``OCCLUSION_DIRS`` directions over the
camera's hemisphere; the cosine-weighted share of them that see a vertex darkens its ambient and fill terms (eye
sockets, beside the nose, under the chin, the mouth's inside). ``Shadows`` holds one renderer's programs and maps.
"""
from __future__ import annotations

import numpy as np

from models.landmarks import shaders

SHADOW_MAP = 512          # key-light shadow map, texels a side
OCCLUSION_MAP = 128       # per environment direction
OCCLUSION_DIRS = 8
SHADOW_BIAS_CM = 0.12     # depth bias of the key light's lookup (times 1 + 3 (1 - n.l))
OCCLUSION_BIAS_CM = 0.5


def light_frame(d: np.ndarray) -> np.ndarray:
    """(3, 3) rows u, v, w: an orthonormal frame with w the (unit) direction toward the light."""
    w = np.asarray(d, np.float64) / np.linalg.norm(d)
    a = np.array([0.0, 1.0, 0.0]) if abs(w[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(a, w)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(w, u), w])


def light_coords(pc: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, float]:
    """(V, 3) orthographic light-space coordinates in [0, 1] (x, y across the map, z = depth from the light,
    0 nearest) of camera-space vertices ``pc``, and the depth range in cm (to turn a bias in cm into z)."""
    q = pc.astype(np.float64) @ light_frame(d).T
    lo, hi = q.min(0), q.max(0)
    half = 0.5 * (hi[:2] - lo[:2]).max() * 1.02 + 1e-6           # square texels, a margin
    mid = 0.5 * (hi[:2] + lo[:2])
    out = np.empty_like(q)
    out[:, :2] = (q[:, :2] - mid) / (2 * half) + 0.5
    depth = max(hi[2] - lo[2], 1e-6) * 1.02
    out[:, 2] = (hi[2] - q[:, 2]) / depth + 0.01
    return out.astype(np.float32), float(depth)


def occlusion_dirs(n: int = OCCLUSION_DIRS) -> np.ndarray:
    """(n, 3) unit directions over the camera's hemisphere (+z toward the camera), a Fibonacci spiral
    from the view axis down to 15 degrees above the silhouette plane."""
    k = np.arange(n) + 0.5
    z = 1.0 - k / n * (1.0 - np.sin(np.radians(15.0)))
    r = np.sqrt(1 - z ** 2)
    a = k * np.pi * (3 - np.sqrt(5))
    return np.stack([r * np.cos(a), r * np.sin(a), z], 1)


class Shadows:
    """The shadow passes of one :class:`models.landmarks.renderer.Renderer` (its context, buffers and mesh)."""

    def __init__(self, renderer):
        self.r = renderer
        n_verts = len(renderer.mesh.labels)
        ctx = renderer.ctx
        self.prog = ctx.program(vertex_shader=shaders.VERT_SHADOW, fragment_shader=shaders.FRAG_SHADOW)
        for k in ("fx", "fy", "near", "far", "inside_col"):
            self.prog[k].value = renderer.prog[k].value
        depth = ctx.program(vertex_shader=shaders.VERT_DEPTH, fragment_shader=shaders.FRAG_DEPTH)
        self.lbuf = ctx.buffer(reserve=n_verts * 16, dynamic=True)
        self.n_verts = n_verts
        self.maps = {}
        for size in (SHADOW_MAP, OCCLUSION_MAP):
            tex = ctx.depth_texture((size, size))
            tex.compare_func = ""
            self.maps[size] = (tex, ctx.framebuffer(depth_attachment=tex))
        self.vao = ctx.vertex_array(self.prog, [(renderer.vbo, "3f 3f 3f 1f 3f", "in_pos", "in_nrm", "in_col", "in_spec",
                                                 "in_tex"), (self.lbuf, "3f 1f", "in_lpos", "in_ao")],
                                    index_buffer=renderer.ibo, index_element_size=4)
        self.depth_vao = ctx.vertex_array(depth, [(self.lbuf, "3f 4x", "in_lpos")], index_buffer=renderer.ibo,
                                          index_element_size=4)

    def depth_pass(self, lpos: np.ndarray, size: int, read: bool) -> np.ndarray | None:
        import moderngl
        buf = np.zeros((self.n_verts, 4), np.float32)
        buf[:, :3] = lpos
        self.lbuf.write(buf)
        tex, fbo = self.maps[size]
        fbo.use()
        fbo.clear(depth=1.0)
        self.r.ctx.enable(moderngl.DEPTH_TEST)
        self.r.ctx.disable(moderngl.CULL_FACE)       # a shadow caster is any triangle, facing either way
        self.depth_vao.render(moderngl.TRIANGLES)
        if read:
            return np.frombuffer(tex.read(), np.float32).reshape(size, size)
        return None

    def vertex_occlusion(self, pc: np.ndarray, nrm: np.ndarray) -> np.ndarray:
        """(V,) environment visibility in [0, 1] per vertex: the cosine-weighted share of ``occlusion_dirs``
        from which the vertex is not hidden by the head, smoothed once over the mesh."""
        seen = np.zeros(len(pc), np.float64)
        weight = np.zeros(len(pc), np.float64)
        s = OCCLUSION_MAP
        for d in occlusion_dirs():
            lpos, depth = light_coords(pc, d)
            zmap = self.depth_pass(lpos, s, read=True)              # row 0 at light-space y = 0 (GL's order)
            ix = np.clip((lpos[:, 0] * s).astype(int), 0, s - 1)
            iy = np.clip((lpos[:, 1] * s).astype(int), 0, s - 1)
            w = np.clip(nrm @ d, 0, None)
            seen += w * (lpos[:, 2] - OCCLUSION_BIAS_CM / depth <= zmap[iy, ix])
            weight += w
        ao = np.where(weight > 1e-6, seen / np.maximum(weight, 1e-6), 1.0)
        mesh = self.r.mesh
        nm = mesh.normal_matrix
        smooth = (nm @ ao[mesh.triangles].mean(1)) / np.maximum(np.asarray(nm.sum(1)).ravel(), 1)
        return smooth.astype(np.float32)

    def prepare(self, pc: np.ndarray, nrm: np.ndarray, ld: np.ndarray, appearance):
        """Render the key light's shadow map and the per-vertex occlusion; the program and VAO that use them."""
        ao = self.vertex_occlusion(pc, nrm) if appearance.occlusion > 0 else np.ones(len(pc), np.float32)
        lpos, depth = light_coords(pc, ld)
        self.depth_pass(lpos, SHADOW_MAP, read=False)
        self.lbuf.write(np.concatenate([lpos, ao[:, None]], 1).astype(np.float32))
        prog = self.prog
        self.maps[SHADOW_MAP][0].use(1)
        prog["shadow_map"].value = 1
        prog["shadow_strength"].value = float(appearance.shadow)
        prog["shadow_radius"].value = float(appearance.shadow_soft)
        prog["shadow_bias"].value = SHADOW_BIAS_CM / depth
        prog["occlusion"].value = float(appearance.occlusion)
        return prog, self.vao
