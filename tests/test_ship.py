"""Shipping a checkpoint (``blendbench ship``): weights + card json + md from a tiny checkpoint, into a tmp
folder (the shipped weights are never touched here)."""
from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from models.training import save_checkpoint

REPO = Path(__file__).resolve().parents[1]


def _blendshape_ckpt(path: Path) -> Path:
    from tiny_models import TINY_MIXER

    from models.blendshapes.mixer import BlendshapeMixer
    from models.blendshapes.train import TrainConfig
    torch.manual_seed(0)
    save_checkpoint(path, BlendshapeMixer(TINY_MIXER), None, 3, TrainConfig(model=TINY_MIXER),
                    {"generator": torch.Generator().get_state(), "wall_seconds": 6.0, "stages": []})
    return path


def _landmark_ckpt(path: Path) -> Path:
    from tiny_models import TINY_LANDMARKS

    from models.landmarks.network import LandmarkNet
    from models.landmarks.train import LandmarkTrainConfig
    from models.landmarks.task import render_set
    torch.manual_seed(0)
    cfg = dataclasses.replace(LandmarkTrainConfig(model=TINY_LANDMARKS), eval_n=4)
    net = LandmarkNet(TINY_LANDMARKS)
    _, lms = render_set(4, 123, augment=False)
    with torch.no_grad():       # as training starts: the mean shape (random weights alone collapse to a point)
        net.fc.bias.copy_(((torch.from_numpy(lms.mean(0)) - net.offset) / net.scale).reshape(-1))
    save_checkpoint(path, net, None, 2, cfg,
                    {"rng": {}, "wall_seconds": 3.0, "evals": [{"step": 2, "avg": 9.0}], "stages": []})
    return path


def test_ship_blendshapes_writes_weights_card_and_metrics(tmp_path, monkeypatch):
    from models.blendshapes import ship as ship_module
    from models.blendshapes.ship import ship
    from models.blendshapes.task import WEIGHTS_DIR
    # the offline-fit row costs a minute whatever the size (fixed L-BFGS iterations; the fitter has its own
    # tests): a stand-in with its shape keeps this test about the shipping
    fit = {"mne": {"lips": 1.0, "eyes": 1.0, "avg": 1.0}, "mae_mean": 0.1}
    monkeypatch.setattr(ship_module, "offline_fit_row", lambda n, seed, noisy: {**fit, "n": n, "noisy": noisy})
    shipped = {p.name: p.stat().st_mtime_ns for p in WEIGHTS_DIR.iterdir()}
    card = ship(_blendshape_ckpt(tmp_path / "bs.ckpt"), tmp_path / "out", n=16, log=lambda _m: None)
    out = tmp_path / "out"
    assert sorted(p.name for p in out.iterdir()) == ["blendshapes.json", "blendshapes.md", "blendshapes.pt"]
    assert json.loads((out / "blendshapes.json").read_text()) == json.loads(json.dumps(card))
    assert card["train"]["steps"] == 3 and card["eval"]["n"] == 16 and card["params"] < 50_000
    assert 0 < card["metrics"]["mne_clean"]["avg"] < 100 and card["offline_fit_noisy"]["mne"] == fit["mne"]
    slim = torch.load(out / "blendshapes.pt", weights_only=False)
    assert "optimizer" not in slim and slim["step"] == 3 and set(slim) >= {"model", "config", "wall_seconds"}
    assert "blendbench ship blendshapes" in (out / "blendshapes.md").read_text()
    assert {p.name: p.stat().st_mtime_ns for p in WEIGHTS_DIR.iterdir()} == shipped


def test_ship_landmarks_writes_weights_card_and_metrics(tmp_path):
    pytest.importorskip("moderngl", reason="the renderer's GL binding")
    from models.landmarks.ship import ship
    card = ship(_landmark_ckpt(tmp_path / "lm.ckpt"), tmp_path / "out", n=2, log=lambda _m: None)
    out = tmp_path / "out"
    assert sorted(p.name for p in out.iterdir()) == ["landmarks.json", "landmarks.md", "landmarks.pt"]
    assert card["eval"] == {**card["eval"], "n": 2, "n_end_to_end": 2}
    assert card["train"]["evals"] == [{"step": 2, "avg": 9.0}]
    assert set(card["metrics"]) >= {"mne_clean", "mne_noisy", "end_to_end", "mne_box_clean_two_passes", "mne_mirror_clean",
                                    "mne_box_clean_two_passes_mirror"}
    assert "blendbench ship landmarks" in (out / "landmarks.md").read_text()


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "harness.cli", "ship", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=300)


def test_ship_command_refuses_what_is_not_a_training_checkpoint(tmp_path):
    bad = tmp_path / "x.ckpt"
    bad.write_bytes(b"not a checkpoint")
    for args in (["blendshapes", str(tmp_path / "missing.ckpt")], ["blendshapes", str(bad)],
                 ["landmarks", str(_blendshape_ckpt(tmp_path / "bs.ckpt")), "--out", str(tmp_path / "o")]):
        r = _cli(*args)
        err = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(err) == 1 and err[0].startswith("error: "), (args, r.stderr[-800:])
    assert not (tmp_path / "o" / "landmarks.json").exists()


def test_interpolated_landmark_weights_are_blended_and_said_on_the_card():
    import importlib.util

    import torch

    from models.landmarks.ship import interpolation_text
    spec = importlib.util.spec_from_file_location("landmark_interpolate", REPO / "research" / "landmark_interpolate.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    base = {"w": torch.zeros(3), "bn.num_batches_tracked": torch.tensor(5)}
    tuned = {"w": torch.ones(3), "bn.num_batches_tracked": torch.tensor(9)}
    mixed = mod.blend(base, tuned, 0.25)
    assert torch.allclose(mixed["w"], torch.full((3,), 0.25)) and int(mixed["bn.num_batches_tracked"]) == 9
    assert interpolation_text(None) == ""
    line = interpolation_text({"alpha": 0.5, "base": "a.pt", "tuned": "b.ckpt", "tuned_step": 7, "rule": "r"})
    assert "0.5 x `a.pt` + 0.5 x the fine-tune" in line and "step 7" in line and "(r)" in line


def test_a_fine_tune_of_a_fine_tune_keeps_the_chain_on_the_card(tmp_path):
    """The weights a fine-tune starts from may be a blended fine-tune themselves: the card lists that history,
    and shipping the same checkpoint again (its init now the file it wrote) does not take itself for its past."""
    from models.landmarks.ship import history_lines, init_provenance, prior_text
    stage = {"from_step": 0, "to_step": 40, "minutes": 1.5, "command": "blendbench train --model landmarks --set x=1"}
    older = tmp_path / "older.pt"
    torch.save({"model": {}, "config": {"init": "first.pt"}, "step": 40, "wall_seconds": 90.0, "stages": [stage],
                "interpolation": {"alpha": 0.5, "base": "first.pt", "tuned": "t.ckpt", "tuned_step": 40}}, older)
    prior = init_provenance(older)
    assert prior["step"] == 40 and prior["interpolation"]["alpha"] == 0.5 and prior["init"] == "first.pt"
    lines = "\n".join(history_lines(prior))
    assert "0 -> 40" in lines and "0.5 x `first.pt`" in lines and prior["sha256"][:12] in lines
    assert "a 40-step fine-tune (1.5 min) blended 0.5" in prior_text(prior)
    origin = {"checkpoint": "/x/new.ckpt", "step": 7}
    torch.save({"model": {}, "config": {"init": str(older)}, "step": 7, "stages": [stage], "prior": prior,
                "shipped_from": origin}, older)                     # what a ship of new.ckpt wrote over it
    assert init_provenance(older, origin) == prior
    assert init_provenance(tmp_path / "missing.pt") is None


def test_a_factor_graft_adds_the_run_minus_its_control_and_the_card_says_so(tmp_path):
    import importlib.util
    import types

    import torch

    from models.landmarks.ship import interpolation_text
    spec = importlib.util.spec_from_file_location("factor_ablation", REPO / "research" / "factor_ablation.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    state = lambda w, var: {"w": torch.full((2,), w), "bn.running_var": torch.full((2,), var)}  # noqa: E731
    torch.save({"model": state(1.0, 1.0), "interpolation": {"alpha": 0.5, "base": "a.pt", "tuned": "b.ckpt"}},
               tmp_path / "onto.ckpt")
    torch.save({"model": state(3.0, 1.5)}, tmp_path / "lashes.ckpt")
    torch.save({"model": state(2.0, 1.0)}, tmp_path / "control.ckpt")
    args = types.SimpleNamespace(onto=tmp_path / "onto.ckpt", runs=tmp_path, member="lashes", lam=0.5,
                                 save=tmp_path / "out.ckpt")
    mod.graft(args)
    out = torch.load(tmp_path / "out.ckpt", weights_only=False)
    assert torch.allclose(out["model"]["w"], torch.full((2,), 1.5))
    assert out["interpolation"]["alpha"] == 0.5 and out["interpolation"]["graft"]["lambda"] == 0.5
    assert "+ 0.5 x (`" in interpolation_text(out["interpolation"])
    import pytest
    args.lam = 3.0                                 # variance 1 + 3 x (0.5 - 1) < 0: refused
    torch.save({"model": state(3.0, 0.5)}, tmp_path / "lashes.ckpt")
    with pytest.raises(SystemExit):
        mod.graft(args)
