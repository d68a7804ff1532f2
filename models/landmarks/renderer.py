"""Offscreen renderer of posed ICT heads (moderngl, standalone EGL context, Mesa llvmpipe).

The image uses exactly the data engine's camera: ``p_cam = R p_head + t``, the
camera looks down -z, ``u = cx + f x / (-z)``, ``v = cy - f y / (-z)`` with
pixel (0, 0) the top-left corner of the top-left pixel. In clip space that is
``(f/cx * x, f/cy * y, ., -z)``; GL's rows run bottom-up, so the read-back is
flipped. The 478 landmarks of :class:`models.face.data_engine.DataEngine` for the
same identity, coefficients and pose therefore sit exactly on the rendered face.

Geometry (ICT polygon ranges): face, head and neck (skin), eye sockets,
optionally mouth socket, gums/tongue and teeth, and both eyeballs. The eyeball
vertices are rotated by the gaze exactly as :class:`models.face.face_model.FaceModel`
rotates the iris landmarks (``gaze_rotations`` about the ``pivot_basis``
centres). ICT's eyeball is two spheres: the outer one (sclera + cornea bulge)
and an inner one whose front cap is the iris, with a hole at the pupil; the
cornea triangles (< ``CORNEA_DEG`` from the eye axis) are dropped so the iris
shows, and the inner sphere is coloured pupil / iris / dark by angle from the axis.

Shading: per-vertex smooth normals, a key directional light (Lambert diffuse +
Blinn-Phong specular), an optional coloured fill light (diffuse only) and ambient,
two-sided; optionally a detail texture in ICT's UV space (``Appearance.texture``,
``models.landmarks.texture``) multiplying the skin albedo; 4x MSAA; the renderer returns
the face composited over the appearance's background. With no fill light and no
texture the arithmetic is exactly that of the one-light shader (same bytes).

Shadows (``Appearance.shadow`` / ``occlusion`` > 0; a second shader, so looks without them keep
their bytes): a key-light shadow map and per-vertex environment occlusion, ``models.landmarks.shadows``.
Eyelashes (``Appearance.lashes``): ICT's lash strips blended over the head, ``models.landmarks.lashes``.
GLSL sources: ``models.landmarks.shaders``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import scipy.sparse as sp
import torch

from models.face import ict
from models.face.data_engine import CameraConfig
from models.errors import BadInput
from models.face.face_model import _fit_sphere_centre, face_model
from models.landmarks import shaders
from models.landmarks.lashes import Lashes
from models.landmarks.shadows import Shadows

# vertex ranges (ICT README, inclusive ends + 1)
SKIN_VERTS = range(0, 11248)
MOUTH_VERTS = range(11248, 13294)
SOCKET_VERTS = range(13294, 14062)
GUMS_VERTS = range(14062, 17039)
TEETH_VERTS = range(17039, 21451)
N_RENDER_VERTS = 24591            # everything up to the eyeballs; the lashes are drawn apart (Appearance.lashes)
# polygon ranges
SKIN_POLYS = range(0, 11144)
MOUTH_POLYS = range(11144, 13226)
SOCKET_POLYS = range(13226, 14034)
GUMS_POLYS = range(14034, 17006)
TEETH_POLYS = range(17006, 21496)
EYEBALL_POLYS = range(21496, 24692)

CORNEA_DEG = 27.0   # outer-sphere triangles nearer the eye axis than this are the (transparent) cornea
IRIS_DEG = 28.0     # inner-sphere vertices within this angle are iris ...
PUPIL_DEG = 9.0     # ... and within this the pupil

# part labels per vertex
SKIN, MOUTH, SOCKET, GUMS, TEETH, SCLERA, IRIS = range(7)


@dataclass
class Appearance:
    """What the renderer needs besides geometry. Colours are RGB in [0, 1].

    ``albedo``: (N_RENDER_VERTS, 3) per-vertex colour; ``specular``: (N_RENDER_VERTS,)
    specular strength; ``light_dir``: unit vector in camera coordinates from the
    surface toward the light; ``background``: (H, W, 3) uint8 or None (mid grey)."""
    albedo: np.ndarray
    specular: np.ndarray
    light_dir: np.ndarray = field(default_factory=lambda: np.array([0.3, 0.4, 1.0]) / np.linalg.norm([0.3, 0.4, 1.0]))
    light_color: np.ndarray = field(default_factory=lambda: np.array([0.85, 0.85, 0.85]))
    ambient: np.ndarray = field(default_factory=lambda: np.array([0.35, 0.35, 0.35]))
    shininess: float = 24.0
    background: np.ndarray | None = None
    fill_dir: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    fill_color: np.ndarray = field(default_factory=lambda: np.zeros(3))
    # (H, W, 3) uint8 detail map in UV space (u in [0, 2] across W, v up), value 128 = x1; None = no texture
    texture: np.ndarray | None = None
    lashes: np.ndarray | None = None   # RGB of the eyelashes (drawn semi-transparent, fading to the tips); None: none
    lash_alpha: float = 0.85           # the upper lashes' opacity at the root (the lower ones: 0.25 of it)
    shadow: float = 0.0            # share of the key light a cast shadow takes away (0: no shadow pass)
    shadow_soft: float = 1.0       # penumbra: percentage-closer filter radius in shadow-map texels
    occlusion: float = 0.0         # how much the environment occlusion darkens ambient + fill (0: none)

    @property
    def shadowed(self) -> bool:
        return self.shadow > 0 or self.occlusion > 0


@dataclass(frozen=True)
class HeadMesh:
    """Static topology of the drawn head: triangles, vertex parts, eye geometry."""
    triangles: np.ndarray          # (T, 3) int32 into the first N_RENDER_VERTS vertices
    labels: np.ndarray             # (N_RENDER_VERTS,) part label
    eye_angle: np.ndarray          # (N_RENDER_VERTS,) degrees from the eye axis (eyeball vertices; else 180)
    normal_matrix: sp.csr_matrix   # (V, T): vertex normal = sum of adjacent face normals
    basis: torch.Tensor            # (154, V * 3): [neutral; identity; ICT expression] rows
    neutral: np.ndarray            # (V, 3) neutral vertices (cm), for appearance fields
    uv: np.ndarray                 # (V, 2) ICT texture coordinates (one corner's where a seam splits a vertex)


def _eye_angles(neutral: np.ndarray) -> np.ndarray:
    fm = face_model()
    ang = np.full(len(neutral), 180.0, np.float32)
    for scl, iris, eyeball, lm in ((ict.LEFT_SCLERA, ict.LEFT_IRIS_VERTS, ict.LEFT_EYEBALL, 473),
                                   (ict.RIGHT_SCLERA, ict.RIGHT_IRIS_VERTS, ict.RIGHT_EYEBALL, 468)):
        c = _fit_sphere_centre(neutral[scl.start:scl.stop].astype(np.float64))
        front = neutral[fm.lm_vertices[lm]].astype(np.float64).T @ fm.lm_bary[lm].astype(np.float64)
        axis = (front - c) / np.linalg.norm(front - c)
        p = neutral[eyeball.start:eyeball.stop] - c
        cap = neutral[iris.start:iris.stop] - c
        for _ in range(3):   # the iris cap's own symmetry axis (the landmark sits off it by a few degrees)
            near = cap[(cap @ axis) / np.linalg.norm(cap, axis=1) > np.cos(np.radians(IRIS_DEG))]
            axis = near.mean(0) / np.linalg.norm(near.mean(0))
        cos = (p @ axis) / np.linalg.norm(p, axis=1)
        ang[eyeball.start:eyeball.stop] = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    return ang


@lru_cache(maxsize=2)
def head_mesh(mouth: bool = True) -> HeadMesh:
    d = ict.load_ict()
    v = N_RENDER_VERTS
    neutral = d["neutral"][:v]
    labels = np.full(v, SKIN, np.int8)
    for rng, lab in ((MOUTH_VERTS, MOUTH), (SOCKET_VERTS, SOCKET), (GUMS_VERTS, GUMS), (TEETH_VERTS, TEETH),
                     (ict.LEFT_SCLERA, SCLERA), (ict.RIGHT_SCLERA, SCLERA),
                     (ict.LEFT_IRIS_VERTS, IRIS), (ict.RIGHT_IRIS_VERTS, IRIS)):
        labels[rng.start:rng.stop] = lab
    ang = _eye_angles(neutral)
    polys = [SKIN_POLYS, SOCKET_POLYS, EYEBALL_POLYS] + ([MOUTH_POLYS, GUMS_POLYS, TEETH_POLYS] if mouth else [])
    tri = np.concatenate([ict.triangles(r) for r in polys]).astype(np.int32)
    cornea = (labels[tri] == SCLERA).all(1) & (ang[tri] < CORNEA_DEG).any(1)
    tri = tri[~cornea]
    t = len(tri)
    nm = sp.csr_matrix((np.ones(3 * t, np.float32), (tri.T.reshape(-1), np.tile(np.arange(t), 3))), shape=(v, t))
    basis = np.concatenate([neutral[None], d["identity_modes"][:, :v], d["expression_modes"][:, :v]])
    return HeadMesh(tri, labels, ang, nm, torch.from_numpy(basis.reshape(len(basis), -1).astype(np.float32)),
                    neutral.astype(np.float32), vertex_uv()[:v])


@lru_cache(maxsize=1)
def vertex_uv() -> np.ndarray:
    """(V, 2) float32 texture coordinates per ICT vertex (``uvs`` are per polygon corner)."""
    d = ict.load_ict()
    f, uf = d["faces"], d["uv_faces"]
    out = np.zeros((len(d["neutral"]), 2), np.float32)
    m = f >= 0
    out[f[m]] = d["uvs"][uf[m]]
    return out


def head_vertices(identity: torch.Tensor, coeffs: torch.Tensor, mesh: HeadMesh | None = None) -> torch.Tensor:
    """(B, N_RENDER_VERTS, 3) posed-expression head vertices (head coordinates, cm), eyeballs gaze-rotated."""
    mesh = mesh or head_mesh()
    fm = face_model()
    identity = torch.as_tensor(identity, dtype=torch.float32).reshape(-1, 100)
    coeffs = torch.as_tensor(coeffs, dtype=torch.float32).reshape(-1, 52)
    w = fm.weights(identity, coeffs)
    x = (w @ mesh.basis).reshape(len(w), N_RENDER_VERTS, 3)
    piv = torch.einsum("bk,kec->bec", w, fm.pivot_basis)
    rot = fm.gaze_rotations(coeffs)
    for e, eyeball in ((0, ict.LEFT_EYEBALL), (1, ict.RIGHT_EYEBALL)):
        sl = slice(eyeball.start, eyeball.stop)
        c = piv[:, e:e + 1]
        x[:, sl] = (x[:, sl] - c) @ rot[:, e].transpose(1, 2) + c
    return x


PART_COLORS = {MOUTH: (0.30, 0.08, 0.08), SOCKET: (0.55, 0.32, 0.30), GUMS: (0.62, 0.25, 0.25),
               TEETH: (0.88, 0.86, 0.78), SCLERA: (0.92, 0.90, 0.88)}
PUPIL_COLOR = (0.02, 0.02, 0.02)
PART_SPECULAR = {SKIN: 0.12, MOUTH: 0.05, SOCKET: 0.1, GUMS: 0.3, TEETH: 0.4, SCLERA: 0.6, IRIS: 0.6}


def base_albedo(mesh: HeadMesh, skin: np.ndarray, iris: np.ndarray) -> np.ndarray:
    """(V, 3) albedo: ``skin`` (V, 3) on skin vertices, fixed part colours, iris/pupil on the inner eye sphere.

    The inner sphere has a hole at the pupil; its far side, seen through it, is pupil-dark too."""
    alb = np.asarray(skin, np.float32).copy()
    for lab, col in PART_COLORS.items():
        alb[mesh.labels == lab] = col
    inner = mesh.labels == IRIS
    a = mesh.eye_angle
    ring = np.clip((a - PUPIL_DEG) / (IRIS_DEG - PUPIL_DEG), 0, 1)[:, None]       # 0 pupil edge -> 1 limbus
    iris_col = np.asarray(iris, np.float32) * (1.1 - 0.5 * ring)                   # darker toward the limbus
    alb[inner] = np.where((a < IRIS_DEG)[inner, None], iris_col[inner], PUPIL_COLOR)
    alb[inner & (a < PUPIL_DEG)] = PUPIL_COLOR
    return np.clip(alb, 0, 1)


def plain_appearance(mesh: HeadMesh | None = None) -> Appearance:
    """A fixed, neutral look (medium skin, brown iris, frontal light, grey background)."""
    mesh = mesh or head_mesh()
    skin = np.tile(np.array([[0.78, 0.58, 0.47]], np.float32), (N_RENDER_VERTS, 1))
    spec = np.array([PART_SPECULAR[int(lab)] for lab in range(7)], np.float32)[mesh.labels]
    return Appearance(base_albedo(mesh, skin, (0.35, 0.22, 0.12)), spec)


def egl_available() -> tuple[bool, str]:
    """Whether a standalone EGL context can be made here, and why not."""
    try:
        import moderngl
    except ImportError as e:
        return False, f"moderngl not installed ({e})"
    try:
        ctx = moderngl.create_context(standalone=True, backend="egl")
    except Exception as e:  # missing libEGL / no EGL device: moderngl raises plain Exception
        return False, f"no EGL context ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})"
    ctx.release()
    return True, ""


class Renderer:
    """One EGL context, one vertex buffer rewritten per frame. Not thread-safe."""

    def __init__(self, camera: CameraConfig | None = None, mouth: bool = True, samples: int = 4,
                 near: float = 5.0, far: float = 500.0):
        import moderngl
        self.camera = camera or CameraConfig()
        self.mesh = head_mesh(mouth)
        self.cull = mouth
        try:
            self.ctx = moderngl.create_context(standalone=True, backend="egl")
        except Exception as e:
            raise BadInput(f"EGL: cannot create an OpenGL context ({e}); install libegl1 libegl-mesa0 "
                           "libgl1-mesa-dri") from None
        s = self.camera.size
        ctx = self.ctx
        self.prog = ctx.program(vertex_shader=shaders.VERT, fragment_shader=shaders.FRAG)
        self.prog["fx"].value = self.camera.focal / self.camera.centre
        self.prog["fy"].value = self.camera.focal / self.camera.centre
        self.prog["near"].value, self.prog["far"].value = near, far
        self.prog["inside_col"].value = PART_COLORS[MOUTH]
        # pos 3, normal 3, colour 3, specular 1, uv 2 + texture weight 1 (skin only)
        self._buf = np.zeros((N_RENDER_VERTS, 13), np.float32)
        self._buf[:, 10:12] = self.mesh.uv / np.array([2.0, 1.0], np.float32)   # the map spans u in [0, 2]
        self.skin = (self.mesh.labels == SKIN).astype(np.float32)
        self.vbo = ctx.buffer(reserve=self._buf.nbytes, dynamic=True)
        self.ibo = ctx.buffer(self.mesh.triangles.astype(np.int32).tobytes())
        self.vao = ctx.vertex_array(self.prog, [(self.vbo, "3f 3f 3f 1f 3f", "in_pos", "in_nrm", "in_col", "in_spec",
                                                 "in_tex")], index_buffer=self.ibo, index_element_size=4)
        self._tex = None
        self.msaa = ctx.framebuffer(color_attachments=[ctx.renderbuffer((s, s), 4, samples=samples)],
                                    depth_attachment=ctx.depth_renderbuffer((s, s), samples=samples))
        self.resolve = ctx.framebuffer(color_attachments=[ctx.renderbuffer((s, s), 4)])
        self._shadows = None  # the shadow passes (models.landmarks.shadows), made on first use
        self._lashes = None   # the eyelash pass (models.landmarks.lashes), made on first use

    def release(self) -> None:
        self.ctx.release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()

    # ---- geometry ------------------------------------------------------------------------
    def camera_vertices(self, identity, coeffs, rotation, translation) -> np.ndarray:
        """(V, 3) camera-space vertices of one head (cm)."""
        return self.to_camera(head_vertices(identity, coeffs, self.mesh)[0], rotation, translation)

    @staticmethod
    def to_camera(x: torch.Tensor, rotation, translation) -> np.ndarray:
        """(V, 3) camera-space points ``R x + t`` of head-space points ``x`` (cm)."""
        r = torch.as_tensor(rotation, dtype=torch.float32).reshape(3, 3)
        t = torch.as_tensor(translation, dtype=torch.float32).reshape(1, 3)
        return (x @ r.T + t).numpy()

    def normals(self, pc: np.ndarray) -> np.ndarray:
        tri = self.mesh.triangles
        a, b, c = pc[tri[:, 0]], pc[tri[:, 1]], pc[tri[:, 2]]
        fn = np.cross(b - a, c - a)
        vn = self.mesh.normal_matrix @ fn
        return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)

    # ---- drawing -------------------------------------------------------------------------
    def render_rgba(self, identity, coeffs, rotation, translation, appearance: Appearance) -> np.ndarray:
        """(H, W, 4) uint8: shaded head, alpha = coverage (0 where background). This renderer's context is made
        current first, and stays current (what it makes later, such as its shadow pass, lives in it): a standalone
        context made since, such as ``egl_available``'s probe, would otherwise take the draw calls and the image
        would be another's."""
        self.ctx.__enter__()
        pc = self.camera_vertices(identity, coeffs, rotation, translation)
        buf = self._buf
        buf[:, 0:3] = pc
        buf[:, 3:6] = self.normals(pc)
        buf[:, 6:9] = appearance.albedo
        buf[:, 9] = appearance.specular
        buf[:, 12] = 0.0 if appearance.texture is None else self.skin
        self.vbo.write(buf)
        ld = np.asarray(appearance.light_dir, np.float64)
        prog, vao = self.prog, self.vao
        if appearance.shadowed:
            if self._shadows is None:
                self._shadows = Shadows(self)
            prog, vao = self._shadows.prepare(pc, buf[:, 3:6], ld, appearance)
        if appearance.texture is not None:
            self._bind_texture(appearance.texture, prog)
        prog["light_dir"].value = tuple(float(v) for v in ld / np.linalg.norm(ld))
        prog["light_col"].value = tuple(float(v) for v in appearance.light_color)
        prog["ambient"].value = tuple(float(v) for v in appearance.ambient)
        prog["shininess"].value = float(appearance.shininess)
        fd = np.asarray(appearance.fill_dir, np.float64)
        prog["fill_dir"].value = tuple(float(v) for v in fd / np.linalg.norm(fd))
        prog["fill_col"].value = tuple(float(v) for v in appearance.fill_color)
        import moderngl
        self.msaa.use()
        self.msaa.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self.ctx.enable(moderngl.DEPTH_TEST | moderngl.CULL_FACE if self.cull else moderngl.DEPTH_TEST)
        vao.render(moderngl.TRIANGLES)
        if appearance.lashes is not None:
            if self._lashes is None:
                self._lashes = Lashes(self)
            self._lashes.draw(identity, coeffs, rotation, translation, appearance, prog)
        self.ctx.copy_framebuffer(self.resolve, self.msaa)
        s = self.camera.size
        img = np.frombuffer(self.resolve.read(components=4, alignment=1), np.uint8).reshape(s, s, 4)
        return img[::-1].copy()

    def _bind_texture(self, tex: np.ndarray, prog=None) -> None:
        import moderngl
        tex = np.ascontiguousarray(np.asarray(tex, np.uint8)[::-1])   # GL rows run bottom-up (v up)
        h, w = tex.shape[:2]
        if self._tex is None or self._tex.size != (w, h):
            if self._tex is not None:
                self._tex.release()
            self._tex = self.ctx.texture((w, h), 3)
            self._tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        self._tex.write(tex.tobytes())
        self._tex.build_mipmaps()
        self._tex.use(0)
        (prog or self.prog)["detail"].value = 0

    def render(self, identity, coeffs, rotation, translation, appearance: Appearance | None = None) -> np.ndarray:
        """(H, W, 3) uint8 RGB: the head over the appearance's background."""
        appearance = appearance or plain_appearance(self.mesh)
        rgba = self.render_rgba(identity, coeffs, rotation, translation, appearance)
        return composite(rgba, appearance.background)

    def render_batch(self, identity, coeffs, rotation, translation, appearances) -> np.ndarray:
        """(N, H, W, 3) uint8 for N samples (tensors with a leading batch axis, one Appearance each)."""
        return np.stack([self.render(identity[i], coeffs[i], rotation[i], translation[i], appearances[i])
                         for i in range(len(appearances))])


def composite(rgba: np.ndarray, background: np.ndarray | None) -> np.ndarray:
    a = rgba[..., 3:4].astype(np.float32) / 255.0
    if background is None:
        bg = np.full(rgba.shape[:2] + (3,), 128, np.float32)
    else:
        bg = np.asarray(background, np.float32)
        if bg.shape != rgba.shape[:2] + (3,):
            raise BadInput(f"background: expected shape {rgba.shape[:2] + (3,)}, got {bg.shape}")
    out = rgba[..., :3].astype(np.float32) + (1 - a) * bg
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)
