"""Evaluation of the blendshape model and the Table-1 rows on held-out identities."""
from __future__ import annotations

import functools
import math

import numpy as np
import torch

from models.blendshapes.task import NOISE_SIGMA_IOD, add_noise, make_eval_set, predict, rebuild
from models.face.data_engine import shared_engine
from models.face.data_engine import euler_to_matrix
from models.blendshapes.fitter import FitConfig, Fitter
from models.blendshapes.mixer import rotation_from_6d
from models.face.mne import mne, per_sample
from models.face.pairwise import pairwise_difference
from models.registry import load_model
from models.face.topology import blendshape_names, regions146

PAPER_TABLE1 = {
    "annotators": {"lips": 2.51, "eyes": 2.15, "avg": 2.33},
    "face_mesh": {"lips": 2.42, "eyes": 2.39, "avg": 2.41},
    "offline_fit": {"lips": 2.67, "eyes": 4.31, "avg": 3.67},
    "pairwise_diff": {"lips": 8.50, "eyes": 8.40, "avg": 8.45},
    "realtime_clean": {"lips": 3.76, "eyes": 3.95, "avg": 3.88},
    "realtime_noisy": {"lips": 3.76, "eyes": 3.95, "avg": 3.88},
    "landmark_model": {"lips": 2.42, "eyes": 2.39, "avg": 2.41},
    "realtime_from_landmark_model": {"lips": 3.76, "eyes": 3.95, "avg": 3.88},
}


def rotation_error_deg(r6: torch.Tensor, r_true: torch.Tensor) -> torch.Tensor:
    r = rotation_from_6d(r6)
    cos = (((r.transpose(1, 2) @ r_true).diagonal(dim1=1, dim2=2).sum(1) - 1) / 2).clamp(-1, 1)
    return torch.rad2deg(torch.acos(cos))


def neutral_baseline(n: int = 2000, seed: int = 0) -> dict[str, float]:
    es = make_eval_set(n, seed, noisy=False)
    c = torch.zeros(n, 52)
    c[:, 0] = 1
    with torch.no_grad():
        return mne(rebuild(c, es), es.extra["batch"].landmarks146)


def evaluate_model(model, n: int = 2000, seed: int = 0) -> dict:
    """Clean / noisy MNE, coefficient MAE per blendshape, rotation error (degrees)."""
    out = {}
    names = blendshape_names()
    for noisy in (False, True):
        es = make_eval_set(n, seed, noisy)
        b = es.extra["batch"]
        c, r6 = predict(model, es.inputs["landmarks"])
        key = "noisy" if noisy else "clean"
        with torch.no_grad():
            out[f"mne_{key}"] = mne(rebuild(c, es), b.landmarks146)
        rot = rotation_error_deg(r6, b.rotation)
        out[f"rotation_deg_{key}"] = {"mean": float(rot.mean()), "median": float(rot.median()),
                                      "p95": float(rot.quantile(0.95))}
        mae = (c - b.coeffs).abs().mean(0)
        out[f"mae_{key}"] = {"mean": float(mae[1:].mean()), "per_blendshape": dict(zip(names, mae.tolist()))}
    out["noisy_input_mne"] = mne(make_eval_set(n, seed, True).inputs["landmarks"],
                                 make_eval_set(n, seed, False).inputs["landmarks"])
    return out


def _in_front(p_head: torch.Tensor, rot: torch.Tensor) -> torch.Tensor:
    """Translation that puts the rotated landmarks' centroid 60 cm straight in front of the camera."""
    c = (p_head @ rot.transpose(1, 2)).mean(1)
    return torch.stack([-c[:, 0], -c[:, 1], -60 - c[:, 2]], 1)


def responsiveness(model, n: int = 64, seed: int = 0) -> dict[str, float]:
    """Per blendshape: mean prediction at true value 1 minus at 0 (others neutral), held-out identities,
    mild random poses."""
    eng = shared_engine()
    g = torch.Generator().manual_seed(seed + 77)
    ident = torch.randn(n, 100, generator=g)
    names = blendshape_names()
    res = {}
    base = torch.zeros(n, 52)
    base[:, 0] = 1
    p0 = eng.face.landmarks(ident, base, eng.sub)
    small = torch.Generator().manual_seed(seed + 78)
    yaw, pitch, roll = [(torch.rand(n, generator=small) * 2 - 1) * math.radians(15) for _ in range(3)]
    rot = euler_to_matrix(yaw, pitch, roll)
    t = _in_front(p0, rot)
    with torch.no_grad():
        pred0 = model(eng.project(p0, rot, t)[..., :2])[0]
        for k, name in enumerate(names):
            if name == "_neutral":
                continue
            cc = torch.zeros(n, 52)
            cc[:, k] = 1
            p1 = eng.face.landmarks(ident, cc, eng.sub)
            pred1 = model(eng.project(p1, rot, t)[..., :2])[0]
            res[name] = float((pred1[:, k] - pred0[:, k]).mean())
    return res


def yaw_sweep(model, yaws=tuple(range(-45, 46, 15)), n: int = 256, seed: int = 0) -> dict:
    """MNE of a fixed set of expressions over a yaw sweep, and L/R blink confusion under yaw."""
    eng = shared_engine()
    g = torch.Generator().manual_seed(seed + 91)
    ident = torch.randn(n, 100, generator=g)
    coeffs = eng.prior.sample(n, g)
    names = blendshape_names()
    bl, br = names.index("eyeBlinkLeft"), names.index("eyeBlinkRight")
    rows = {}
    p = eng.face.landmarks(ident, coeffs, eng.sub)
    for yaw in yaws:
        z = torch.zeros(n)
        rot = euler_to_matrix(torch.full((n,), math.radians(yaw)), z, z)
        t = _in_front(p, rot)
        x = eng.project(p, rot, t)[..., :2]
        with torch.no_grad():
            pc = model(x)[0]
            e = per_sample(eng.rebuild146(pc, ident, rot, t), x)["avg"].mean()
            # blink: left only vs right only, same identities
            one = torch.zeros(n, 52)
            one[:, bl] = 1
            pl = model(eng.project(eng.face.landmarks(ident, one, eng.sub), rot, t)[..., :2])[0]
        rows[int(yaw)] = {"mne_avg": float(e), "blinkL_pred_left": float(pl[:, bl].mean()),
                          "blinkL_pred_right": float(pl[:, br].mean())}
    front = rows[0]["mne_avg"] if 0 in rows else min(r["mne_avg"] for r in rows.values())
    worst = max(r["mne_avg"] for r in rows.values())
    return {"rows": rows, "frontal": front, "worst": worst, "worst_ratio": worst / front}


def offline_fit_row(n: int = 500, seed: int = 0, fit_identity: bool = False, noisy: bool = False,
                    l1: float = 0.0) -> dict:
    """The fitter on held-out samples; ``noisy`` fits the jittered inputs (the real-time model's
    noisy row), scored against the clean truth: what an optimizer alone recovers from that noise;
    ``l1`` is the fitter's sparsity prior (``FitConfig.l1``)."""
    es = make_eval_set(n, seed, noisy=noisy)
    b = es.extra["batch"]
    fitter = Fitter(shared_engine(), FitConfig(fit_identity=fit_identity, l1=l1))
    r = fitter.fit(torch.as_tensor(es.inputs["landmarks"]), None if fit_identity else b.identity)
    with torch.no_grad():
        # rebuilt on the true identity and pose, like the real-time rows
        m = mne(rebuild(r.coeffs, es), b.landmarks146)
        m_fit = mne(r.landmarks, b.landmarks146)
    mae = (r.coeffs - b.coeffs).abs().mean(0)
    names = blendshape_names()
    return {"mne": m, "mne_own_pose": m_fit, "faces_per_s": n / r.seconds, "seconds": r.seconds,
            "mae_mean": float(mae[1:].mean()), "mae_per_blendshape": dict(zip(names, mae.tolist()))}


def oracle_fit(es, lam: float, sigma_iod: float, known_identity: bool = True, iters: int = 60) -> torch.Tensor:
    """Coefficients fitted to ``es``'s inputs given the TRUE rigid pose and, if ``known_identity``,
    the TRUE identity (more than any model is given): L-BFGS on the Gaussian negative log-likelihood
    (noise ``sigma_iod`` x IOD per coordinate) plus a sparsity prior ``lam * sum(c)`` (MAP under a
    Laplace-like prior; lam = 0 is least squares), projected to [0, 1]. Without the identity, the 100
    identity weights are fitted too under the data engine's own N(0, identity_std^2) prior. A
    yardstick for what the input leaves recoverable, not a proof of a floor (a posterior mean under
    the exact prior could do somewhat better)."""
    b = es.extra["batch"]
    y = torch.as_tensor(es.inputs["landmarks"])
    reg = regions146()
    iod = (y[:, reg.left_outer] - y[:, reg.right_outer]).norm(dim=-1)[:, None, None]
    # noise s.d. in % of IOD; clean input still needs a finite prior weight (floor 0.2x: best of 0.05 / 0.1 / 0.2)
    sigma = max(sigma_iod, 0.2 * NOISE_SIGMA_IOD) * 100
    x = torch.full((len(y), 52), 0.05, requires_grad=True)
    z = torch.zeros(len(y), b.identity.shape[1], requires_grad=not known_identity)
    std = shared_engine().cfg.identity_std
    opt = torch.optim.LBFGS([x] if known_identity else [x, z], lr=1, max_iter=iters, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        c = x.clamp(0, 1)
        identity = b.identity if known_identity else z
        pred = shared_engine().rebuild146(c, identity, b.rotation, b.translation)   # differentiable, unlike rebuild()
        nll = (((pred - y) / iod * 100) ** 2).sum((1, 2)) / (2 * sigma ** 2)
        loss = nll + lam * c.sum(1)
        if not known_identity:
            loss = loss + 0.5 * ((z / std) ** 2).sum(1)
        loss = loss.sum()
        loss.backward()
        return loss

    for _ in range(3 if known_identity else 4):
        opt.step(closure)
    return x.detach().clamp(0, 1)


def noise_level_set(n: int, seed: int, level: float):
    """The held-out set of (n, seed) with Gaussian jitter of ``level`` x the 2.4 %-MNE noise
    (level 1 has the noisy row's strength; level 0 is the clean row)."""
    es = make_eval_set(n, seed, noisy=False)
    g = torch.Generator().manual_seed(seed + 7919 + int(round(level * 1000)))
    x = add_noise(es.extra["batch"].landmarks146, g, level * NOISE_SIGMA_IOD)
    es.inputs["landmarks"] = x.numpy().astype(np.float32)
    return es


@functools.lru_cache(maxsize=1)
def _held_out_renders(n: int, seed: int, renderer=None):
    """The end-to-end renders of (n, seed), kept so the clean and the artefact rows render them once."""
    from models.landmarks.appearance import render_samples
    from models.landmarks.task import EVAL_SEED_OFFSET, default_renderer

    s = seed + EVAL_SEED_OFFSET
    batch = shared_engine().sample(n, torch.Generator().manual_seed(s), full=True)
    rng = np.random.default_rng(s)
    imgs, lms = render_samples(renderer or default_renderer(), batch, rng, augment=False)
    imgs.setflags(write=False)
    return batch, imgs, lms, rng.bit_generator.state


@torch.no_grad()
def end_to_end(n: int = 100, seed: int = 0, blendshapes_ckpt=None, landmarks_ckpt=None,
               artefacts: bool = False, landmark_model=None, renderer=None) -> dict:
    """Image -> landmark model (two passes: box crop, then tracked crop) -> 146 subset -> blendshape model
    -> rebuilt on the true identity and pose.

    Held-out renders of the landmark model's eval seeds (``landmark_task``), random looks; ``artefacts``
    adds the camera artefacts (blur, noise, JPEG) but no crop jitter, so the true pose still holds.
    Returns {"landmark_model": MNE of its 146 points, "realtime_from_landmarks": MNE of the rebuilt
    landmarks, "realtime_true_landmarks": the same model fed the true landmarks} (lips / eyes / avg, %).
    ``landmark_model``: a torch module to use instead of the registered ``landmarks`` (``landmarks_ckpt``);
    ``renderer``: default ``models.landmarks.task.default_renderer``."""
    from models.landmarks.appearance import LookConfig, degrade
    from models.landmarks.task import predict
    from models.face.topology import subset146
    from models.landmarks.tracking import two_pass

    batch, imgs, lms, rng_state = _held_out_renders(n, seed, renderer)
    rng = np.random.default_rng()
    rng.bit_generator.state = rng_state   # as if the artefacts were drawn right after the render
    if artefacts:
        imgs = np.stack([degrade(im, rng, LookConfig()) for im in imgs])
    lm_model = landmark_model if landmark_model is not None else load_model("landmarks", landmarks_ckpt)
    lm, _ = two_pass(lambda x: predict(lm_model, x), imgs.astype(np.float32) / 255.0)   # as the pipeline does
    pred = torch.from_numpy(lm[:, subset146(), :2])
    truth = torch.from_numpy(lms[:, subset146(), :2])
    bs = load_model("blendshapes", blendshapes_ckpt)
    rebuilt = lambda x: shared_engine().rebuild146(bs(x)[0], batch.identity, batch.rotation, batch.translation)  # noqa: E731
    with torch.no_grad():
        mae = float((bs(pred)[0] - batch.coeffs).abs()[:, 1:].mean())     # nothing true handed: coefficients vs truth
    return {"landmark_model": mne(pred, truth), "realtime_from_landmarks": mne(rebuilt(pred), truth),
            "realtime_true_landmarks": mne(rebuilt(truth), truth), "coef_mae_from_landmarks": mae,
            "n": n, "seed": seed, "artefacts": artefacts}


# what each Table-1 row is handed of the truth (the paper's rows are not told): fit = used to compute the
# coefficients, score = the coefficients are rebuilt on it before the MNE is taken
GIVEN = {
    "pairwise_diff": "mean identity", "pairwise_diff_no_mouthClose": "mean identity",
    "neutral_baseline": "true identity + pose (score)",
    "offline_fit": "true identity (fit) + true identity and pose (score)",
    "offline_fit_identity_fitted": "nothing: own identity and pose (fit and score)",
    "realtime_clean": "true identity + pose (score)", "realtime_noisy": "true identity + pose (score)",
    "landmark_model": "nothing", "realtime_from_landmark_model": "true identity + pose (score)",
}


def table1(checkpoint=None, n: int = 2000, n_fit: int = 500, seed: int = 0, n_images: int = 100) -> dict:
    model = load_model("blendshapes", checkpoint)
    ev = evaluate_model(model, n, seed)
    fit = offline_fit_row(n_fit, seed)
    fit_id = offline_fit_row(n_fit, seed, fit_identity=True)
    rows = {
        "pairwise_diff": pairwise_difference(),
        "pairwise_diff_no_mouthClose": pairwise_difference(exclude=("mouthClose",)),
        "neutral_baseline": neutral_baseline(n, seed),
        "offline_fit": fit["mne"],
        "offline_fit_identity_fitted": fit_id["mne_own_pose"],
        "realtime_clean": ev["mne_clean"],
        "realtime_noisy": ev["mne_noisy"],
    }
    # coefficient MAE vs the true coefficients (mean over the 51 shapes): no identity or pose enters it
    coef_mae = {"offline_fit": fit["mae_mean"], "offline_fit_identity_fitted": fit_id["mae_mean"],
                "realtime_clean": ev["mae_clean"]["mean"], "realtime_noisy": ev["mae_noisy"]["mean"]}
    notes = {}
    if n_images:
        try:
            e2e = end_to_end(n_images, seed, checkpoint)
            rows["landmark_model"] = e2e["landmark_model"]
            rows["realtime_from_landmark_model"] = e2e["realtime_from_landmarks"]
            coef_mae["realtime_from_landmark_model"] = e2e["coef_mae_from_landmarks"]
        # no EGL (BadInput), no moderngl (ImportError), missing/corrupt landmark weights (OSError, ValueError):
        # the landmark rows are left out, with the reason; anything else is a bug and propagates
        except (ValueError, OSError, ImportError) as e:
            notes["landmark_rows"] = f"skipped: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
    return {"rows": rows, "paper": PAPER_TABLE1, "n": n, "n_fit": n_fit, "seed": seed, "n_images": n_images,
            "notes": notes, "coef_mae": coef_mae, "given": GIVEN,
            "fit_faces_per_s": fit["faces_per_s"], "rotation_deg": ev["rotation_deg_clean"],
            "noisy_input_mne": ev["noisy_input_mne"]}


@torch.no_grad()
def identifiability(yaw_deg: float = 0.0) -> dict[str, dict[str, float]]:
    """How well the 146 2D landmarks can tell each blendshape apart, on the mean identity.

    Per shape: ``motion`` = mean 2D landmark displacement of 0 -> 1, % of IOD; ``unique`` = the share of
    that displacement no non-negative mix of the other 50 shapes plus a small rigid motion (rotation,
    translation, scale) explains (non-negative least squares after projecting out the rigid motion).
    A shape with a small ``unique`` is one the landmarks barely distinguish from others: a model
    trained with an L2 loss splits it among its look-alikes. ``distinct_pct`` = motion x unique: the
    part of the motion that is the shape's own, % of IOD (compare: the noisy row's input landmarks are
    off by 2.4 % of IOD each)."""
    from scipy.optimize import nnls

    eng, names = shared_engine(), blendshape_names()
    ident = torch.zeros(1, 100)
    rot = euler_to_matrix(torch.tensor([math.radians(yaw_deg)]), torch.zeros(1), torch.zeros(1))
    base = torch.zeros(1, 52)
    p0 = eng.face.landmarks(ident, base, eng.sub)
    t = _in_front(p0, rot)
    x0 = eng.project(p0, rot, t)[0, :, :2]
    r = regions146()
    iod = float((x0[r.left_outer] - x0[r.right_outer]).norm())
    cols = []
    for k in range(1, 52):
        cc = base.clone()
        cc[0, k] = 1
        cols.append((eng.project(eng.face.landmarks(ident, cc, eng.sub), rot, t)[0, :, :2] - x0).reshape(-1))
    d = torch.stack(cols, 1).double() / iod                                   # (292, 51)
    eps, rigid = 1e-3, []
    for axis in range(3):
        w = torch.zeros(3)
        w[axis] = eps
        rr = euler_to_matrix(w[:1], w[1:2], w[2:]) @ rot
        rigid.append((eng.project(p0, rr, t)[0, :, :2] - x0).reshape(-1) / eps)
    for axis in range(2):
        rigid.append(torch.zeros_like(x0).index_fill_(1, torch.tensor([axis]), 1.0).reshape(-1))
    rigid.append((x0 - x0.mean(0)).reshape(-1))
    q, _ = torch.linalg.qr(torch.stack(rigid, 1).double() / iod)
    d_perp = d - q @ (q.T @ d)
    out = {}
    for j, name in enumerate(names[1:]):
        others = torch.cat([d_perp[:, :j], d_perp[:, j + 1:]], 1).numpy()
        _, res = nnls(others, d_perp[:, j].numpy())
        motion = float(d[:, j].reshape(-1, 2).norm(dim=1).mean()) * 100
        norm = float(d[:, j].norm())
        unique = res / norm if norm > 0 else 0.0
        out[name] = {"motion_pct": round(motion, 3), "unique": round(unique, 3),
                     "distinct_pct": round(motion * unique, 3)}
    return out
