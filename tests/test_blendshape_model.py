"""Blendshape model: architecture contract, tiny training, fitter, shipped weights."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from models.blendshapes.task import make_eval_set
from models.face.data_engine import shared_engine
from models.blendshapes.fitter import FitConfig, Fitter
from models.blendshapes.mixer import BlendshapeMixer, MixerConfig, flops_per_sample, rotation_from_6d
from models.training import count_params
from models.face.mne import mne
from models.registry import get_model, load_model
from models.blendshapes.train import TrainConfig, losses, lr_at, train
from models.errors import BadInput

TINY = dict(tokens=16, channels=16, blocks=1, token_hidden=32, channel_hidden=32, head_channels=4)


def test_mixer_shapes_ranges_and_invariance():
    m = BlendshapeMixer(MixerConfig(**TINY)).eval()
    x = torch.rand(5, 146, 2) * 100 + 50
    c, r = m(x)
    assert c.shape == (5, 52) and r.shape == (5, 6)
    assert (c >= 0).all() and (c <= 1).all()
    c2, _ = m(x * 2.5 + 30)    # translation and scale invariant by construction
    assert torch.allclose(c, c2, atol=1e-5)


def test_train_and_eval_paths_agree():
    m = BlendshapeMixer(MixerConfig(**TINY))
    x = torch.rand(3, 146, 2) * 100
    m.train()
    a = m(x)[0]
    m.eval()
    b = m(x)[0]
    assert torch.allclose(a, b, atol=1e-6)


def test_param_and_flop_count_of_shipped_config():
    m = BlendshapeMixer(MixerConfig())
    assert 250_000 < count_params(m) < 600_000
    assert 10e6 < flops_per_sample(m.cfg) < 100e6


def test_rotation_from_6d_is_orthonormal():
    r = rotation_from_6d(torch.randn(10, 6))
    eye = torch.eye(3).expand(10, 3, 3)
    assert torch.allclose(r.transpose(1, 2) @ r, eye, atol=1e-5)
    assert torch.allclose(torch.linalg.det(r), torch.ones(10), atol=1e-5)


def test_lr_schedule_warmup_and_anneal():
    cfg = TrainConfig(steps=1000, warmup=10)
    assert lr_at(0, cfg) < lr_at(9, cfg) <= cfg.lr
    assert lr_at(999, cfg) == pytest.approx(cfg.lr_min, rel=0.05)


def test_config_overrides_checked():
    cfg = TrainConfig.from_overrides({"steps": "5", "model.blocks": "2"})
    assert cfg.steps == 5 and cfg.model.blocks == 2
    with pytest.raises(BadInput, match="unknown key"):
        TrainConfig.from_overrides({"stepz": "5"})
    with pytest.raises(BadInput, match="not a int"):
        TrainConfig.from_overrides({"steps": "many"})


def test_tiny_training_loss_falls_and_resumes(tmp_path):
    cfg = TrainConfig.from_overrides({f"model.{k}": v for k, v in TINY.items()})
    cfg.steps, cfg.batch, cfg.warmup, cfg.compile, cfg.ckpt_every, cfg.lr = 60, 128, 5, False, 30, 3e-3
    out = tmp_path / "tiny.ckpt"
    res = train(cfg, out, progress=False, log=lambda *a: None)
    assert res["step"] == 60 and out.exists()
    assert res["last"]["loss"] < 0.7 * res["first"]["loss"]
    cfg.steps = 70
    msgs = []
    res2 = train(cfg, out, progress=False, log=msgs.append)
    assert res2["step"] == 70 and any("resumed" in m for m in msgs)
    st = torch.load(out, weights_only=False)["stages"]   # each invocation is a stage, with its command
    assert [(x["from_step"], x["to_step"]) for x in st] == [(0, 60), (60, 70)]
    assert "--set steps=70" in st[1]["command"] and "--set model.channels=" in st[1]["command"]


def test_losses_are_finite_and_rebuild_matches_truth():
    cfg = TrainConfig()
    b = shared_engine().sample(8, torch.Generator().manual_seed(0))
    rebuilt = shared_engine().rebuild146(b.coeffs, b.identity, b.rotation, b.translation)
    assert torch.allclose(rebuilt, b.landmarks146, atol=1e-3)
    m = BlendshapeMixer(MixerConfig(**TINY))
    ls = losses(m, b, torch.Generator().manual_seed(1), cfg)
    assert all(torch.isfinite(v) for v in ls.values())


def test_landmark_model_pairs_join_a_batch_as_given_inputs(tmp_path):
    """pred_dir pairs: appended to the engine's batch with their truth; their inputs are the given points."""
    from models.blendshapes.predicted import FIELDS, load_pairs
    from models.blendshapes.train import with_pairs
    from models.errors import BadInput
    with pytest.raises(BadInput, match="no pairs"):
        load_pairs(tmp_path)
    src = shared_engine().sample(6, torch.Generator().manual_seed(2))
    arrays = {k: getattr(src, k).numpy() for k in FIELDS if k != "pred146"}
    arrays["pred146"] = arrays["landmarks146"] + 3.0
    np.savez(tmp_path / "pairs_0000.npz", **arrays)
    pairs = load_pairs(tmp_path)
    b = shared_engine().sample(4, torch.Generator().manual_seed(0))
    merged, given = with_pairs(b, pairs, torch.tensor([1, 5]))
    assert len(merged) == 6 and torch.equal(merged.coeffs[4:], pairs["coeffs"][[1, 5]])
    assert torch.equal(given, pairs["landmarks146"][[1, 5]] + 3.0)
    m = BlendshapeMixer(MixerConfig(**TINY))
    ls = losses(m, merged, torch.Generator().manual_seed(1), TrainConfig(), given)
    assert all(torch.isfinite(v) for v in ls.values())


def test_fitter_recovers_clean_samples():
    es = make_eval_set(64, seed=3, noisy=False)
    b = es.extra["batch"]
    r = Fitter(shared_engine(), FitConfig(iters=300)).fit(b.landmarks146, b.identity)
    assert r.coeffs.min() >= 0 and r.coeffs.max() <= 1
    assert mne(r.landmarks, b.landmarks146)["avg"] < 0.3
    assert float((r.coeffs - b.coeffs)[:, 1:].abs().mean()) < 0.1


def test_fitter_sparsity_prior_pulls_coefficients_down():
    es = make_eval_set(16, seed=4, noisy=True)
    y, ident = torch.as_tensor(es.inputs["landmarks"]), es.extra["batch"].identity
    plain = Fitter(shared_engine(), FitConfig(iters=60)).fit(y, ident).coeffs
    sparse = Fitter(shared_engine(), FitConfig(iters=60, l1=1.0)).fit(y, ident).coeffs
    assert float(sparse[:, 1:].sum()) < float(plain[:, 1:].sum())


def test_fit_cli_rejects_negative_l1():
    r = subprocess.run([sys.executable, "-m", "harness.cli", "fit", "--n", "4", "--l1", "-1"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "--l1" in r.stderr


def test_fitter_rejects_bad_landmarks():
    f = Fitter(shared_engine())
    with pytest.raises(BadInput, match="NaN"):
        f.fit(torch.full((2, 146, 2), float("nan")), torch.zeros(2, 100))
    with pytest.raises(BadInput, match="expected"):
        f.fit(torch.zeros(2, 100, 2), torch.zeros(2, 100))


def test_eval_set_noise_level_matches_face_mesh_level():
    clean = make_eval_set(500, 0, False)
    noisy = make_eval_set(500, 0, True)
    m = mne(noisy.inputs["landmarks"], clean.inputs["landmarks"])
    assert m["avg"] == pytest.approx(2.4, abs=0.15)


def test_noise_level_set_scales_the_jitter():
    from models.blendshapes.evaluate import noise_level_set
    clean = make_eval_set(200, 0, False).inputs["landmarks"]
    assert np.array_equal(noise_level_set(200, 0, 0.0).inputs["landmarks"], clean)
    half = mne(noise_level_set(200, 0, 0.5).inputs["landmarks"], clean)["avg"]
    assert half == pytest.approx(1.2, abs=0.1)


def test_oracle_fit_knows_more_with_the_identity():
    from models.blendshapes.evaluate import noise_level_set, oracle_fit
    from models.blendshapes.task import NOISE_SIGMA_IOD, rebuild
    es = noise_level_set(24, 5, 0.5)
    truth = es.extra["batch"].landmarks146
    with torch.no_grad():
        known = mne(rebuild(oracle_fit(es, 10.0, 0.5 * NOISE_SIGMA_IOD, iters=30), es), truth)["avg"]
        unknown = mne(rebuild(oracle_fit(es, 10.0, 0.5 * NOISE_SIGMA_IOD, known_identity=False, iters=30), es),
                      truth)["avg"]
    assert known < unknown < 2.0


def test_cli_data_bench_and_write(tmp_path):
    out = tmp_path / "d.npz"
    r = subprocess.run([sys.executable, "-m", "harness.cli", "data", "--n", "300", "--seed", "4", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    d = np.load(out)
    assert d["landmarks146"].shape == (300, 146, 2) and d["landmarks478"].shape == (300, 478, 3)
    assert d["coeffs"].shape == (300, 52)
    r = subprocess.run([sys.executable, "-m", "harness.cli", "data", "--n", "20000", "--bench"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip().splitlines()[-1].startswith("pairs/s: ")
    r = subprocess.run([sys.executable, "-m", "harness.cli", "data", "--n", "-3", "--bench"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and r.stderr.startswith("error:") and "Traceback" not in r.stderr


shipped = get_model("blendshapes").weights
needs_weights = pytest.mark.skipif(not shipped.exists(), reason=f"shipped weights {shipped} not present")


@needs_weights
def test_shipped_weights_reproduce_model_card():
    card = json.loads((shipped.parent / "blendshapes.json").read_text())
    m = load_model("blendshapes")
    from models.blendshapes.evaluate import evaluate_model
    res = evaluate_model(m, n=card["eval"]["n"], seed=card["eval"]["seed"])
    for k in ("lips", "eyes", "avg"):
        assert res["mne_clean"][k] == pytest.approx(card["metrics"]["mne_clean"][k], abs=0.02)
        assert res["mne_noisy"][k] == pytest.approx(card["metrics"]["mne_noisy"][k], abs=0.03)


def test_table1_json_cli(tmp_path):
    r = subprocess.run([sys.executable, "-m", "harness.cli", "table1", "--json", "--n", "200", "--n-fit", "32",
                        "--n-images", "8", "--out-dir", str(tmp_path)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout.strip().splitlines()[-1])["rows"]
    assert set(rows["pairwise_diff"]) == {"lips", "eyes", "avg"}
    if shipped.exists():
        assert {"neutral_baseline", "offline_fit", "offline_fit_identity_fitted", "realtime_clean",
                "realtime_noisy"} <= set(rows)
        doc = json.loads((tmp_path / "table1.json").read_text())
        assert doc["given"]["offline_fit_identity_fitted"].startswith("nothing") and "realtime_clean" in doc["coef_mae"]
        assert "| handed of the truth |" in (tmp_path / "table1.md").read_text()
    notes = json.loads((tmp_path / "table1.json").read_text())["notes"]
    if "landmark_rows" not in notes:     # rendered: both landmark rows are there
        assert {"landmark_model", "realtime_from_landmark_model"} <= set(rows)
    else:
        assert notes["landmark_rows"].startswith("skipped: ")
    assert (tmp_path / "table1.md").exists() and (tmp_path / "table1.json").exists()


def test_definition_adapter_maps_another_placement_back(tmp_path):
    """A placement that differs from ours by a per-point offset in the eye-corner frame (as another landmark
    model's does) is mapped back by both adapter kinds, at any face size; it saves and loads; a bad file fails."""
    from models.blendshapes.definition import DefinitionAdapter, frame
    from models.errors import BadInput
    ours = shared_engine().sample(900, torch.Generator().manual_seed(3)).landmarks146.numpy().astype(np.float64)
    _, c, s = frame(ours)
    offset = np.random.default_rng(0).normal(0, 0.03, (146, 2))
    theirs = ours + offset * s
    fit, held = slice(0, 768), slice(768, 900)           # 768 faces, as blendbench fits it
    before = np.abs(theirs[held] - ours[held]).mean()
    for kind in ("offset", "linear"):
        a = DefinitionAdapter(kind).fit(theirs[fit], ours[fit])
        after = np.abs(a(theirs[held]) - ours[held]).mean()
        assert after < (0.05 if kind == "offset" else 0.3) * before, (kind, before, after)   # ridge shrinks a little
        b = DefinitionAdapter.load(a.save(tmp_path / f"{kind}.npz"))
        np.testing.assert_allclose(b(theirs[held]), a(theirs[held]), atol=1e-4)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(BadInput, match="not a definition adapter"):
        DefinitionAdapter.load(tmp_path / "bad.npz")
