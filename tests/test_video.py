"""Video: synthetic sequences, filters, calibration, lag metric, frame sources, the tracking loop, run on a video."""
import json

import cv2
import numpy as np
import pytest

from harness.cli import main
from harness.video.filters import (DEFAULTS, FilterConfig, NeutralCalibration, OneEuro, OneEuroParams, calibrate_streams,
                             filter_streams)
from harness.video.temporal import lag_frames, landmark_jitter
from harness.video.loop import VideoTracker, open_frames
from models.errors import BadInput
from models.face.sequences import FRAMES, KINDS, make_sequence
from models.face.topology import blendshape_names

TINY = ("landmarks-tiny", "blendshapes-tiny")


@pytest.mark.parametrize("kind", KINDS)
def test_sequences_are_seeded_and_consistent(kind):
    a, b = make_sequence(kind, 3), make_sequence(kind, 3)
    assert len(a) == FRAMES[kind] and a.landmarks478.shape == (len(a), 478, 3) and a.coeffs.shape == (len(a), 52)
    assert np.array_equal(a.landmarks478, b.landmarks478)
    assert not np.array_equal(a.identity, make_sequence(kind, 3, split="val").identity)
    assert np.isfinite(a.landmarks478).all() and a.coeffs.min() >= 0 and a.coeffs.max() <= 1
    if kind == "leave":
        assert a.inside.min() == 0 and a.inside[0] == 1 and a.inside[-1] == 1
    else:
        assert a.inside.min() == 1


def test_still_sequence_barely_moves_and_steps_jump():
    still = make_sequence("still", 0)
    ok = np.ones(len(still), bool)
    iod = np.linalg.norm(still.landmarks478[:, 263, :2] - still.landmarks478[:, 33, :2], axis=-1)
    assert landmark_jitter(still.landmarks146, iod, ok) < 0.1            # the sway: < 0.1 % IOD a frame
    step = make_sequence("mouth_step", 0)
    j = blendshape_names().index("jawOpen")
    assert step.coeffs[29, j] == 0 and step.coeffs[30, j] == pytest.approx(0.7)


def test_rest_offset_shapes_the_face_but_not_the_truth():
    seq = make_sequence("calib", 1, rest_offset=True)
    j = blendshape_names().index("eyeBlinkLeft")
    r = seq.rest_offset["eyeBlinkLeft"]
    assert seq.coeffs[0, j] == 0 and seq.geometry_coeffs[0, j] == pytest.approx(r)
    assert seq.geometry_coeffs[:, j].max() == pytest.approx(1.0)             # a blink still closes the eye


def test_one_euro_smooths_rest_and_follows_a_step():
    rng = np.random.default_rng(0)
    f = OneEuro(OneEuroParams(0.5, 2.0), 30.0)
    noisy = 0.2 + rng.normal(0, 0.01, 300)
    out = np.array([f(np.array([x]))[0] for x in noisy])
    assert np.std(np.diff(out[50:])) < np.std(np.diff(noisy[50:])) / 5
    f.reset()
    step = np.r_[np.zeros(30), np.ones(30)]
    out = np.array([f(np.array([x]))[0] for x in step])
    assert out[32] > 0.8 and out[-1] > 0.99


def test_filter_streams_restart_on_a_new_track():
    lm = np.r_[np.zeros((5, 2, 2)), np.ones((5, 2, 2)) * 100]
    co = np.r_[np.zeros((5, 3)), np.ones((5, 3))]
    cfg = FilterConfig("one-euro", OneEuroParams(0.1, 0.0), OneEuroParams(0.1, 0.0))
    _, smooth = filter_streams(cfg, lm, co, np.ones(10), 30.0)
    assert smooth[5, 0] < 0.1                                               # one track: heavily smoothed
    fl, fc = filter_streams(cfg, lm, co, np.ones(10), 30.0, track=np.r_[np.zeros(5), np.ones(5)])
    assert fc[5, 0] == 1.0 and fl[5, 0, 0] == 100.0                         # new track: starts fresh
    raw_l, raw_c = filter_streams(FilterConfig("none"), lm, co, np.ones(10), 30.0)
    assert np.array_equal(raw_c, co)


def test_neutral_calibration_maps_rest_to_zero_and_keeps_one():
    cal = NeutralCalibration(3, untouched=())
    rest = np.array([0.2, 0.0, 0.1])
    for _ in range(3):
        cal.observe(rest)
    assert cal.ready
    assert np.allclose(cal(rest), 0) and np.allclose(cal(np.ones(3)), 1)
    assert cal(np.array([0.6, 0.5, 0.1]))[0] == pytest.approx(0.5)
    out, r = calibrate_streams(np.tile(rest, (10, 1)), 4)
    assert np.allclose(out[4:, 1:], 0) and np.allclose(r, rest) and np.allclose(out[:, 0], 0.2)   # _neutral kept
    with pytest.raises(BadInput):
        NeutralCalibration(0)


def test_eye_ceiling_maps_the_pipelines_closed_eye_to_one_and_a_dead_zone_mutes_rest_noise():
    cal = NeutralCalibration(1, untouched=(), ceiling={1: 0.45})
    cal.observe(np.array([0.1, 0.05]))
    assert cal(np.array([0.1, 0.45])) == pytest.approx([0.0, 1.0])
    assert cal(np.array([1.0, 0.25]))[1] == pytest.approx(0.5)
    cal(np.array([0.1, 0.65]))                                    # a fuller blink of this user raises the top
    assert cal(np.array([0.1, 0.25]))[1] == pytest.approx(0.2 / (0.9 * 0.65 - 0.05))
    rest = 0.2 + np.random.default_rng(0).normal(0, 0.01, (60, 1))
    plain, _ = calibrate_streams(rest, 30, untouched=(), dead_zone=0)
    muted, _ = calibrate_streams(rest, 30, untouched=(), dead_zone=4)
    assert (plain[30:] > 0).mean() > 0.3 and np.all(muted[30:] == 0)
    assert calibrate_streams(np.r_[rest, [[1.0]]], 30, untouched=(), dead_zone=4)[0][-1, 0] == 1.0


def _blink_truth():
    from harness.video.blinks import EYES, FRAMES, LAYOUT, segment_labels
    truth = np.zeros((FRAMES, 52))
    eyes = [blendshape_names().index(e) for e in EYES]
    for name, a, b in LAYOUT:
        if name == "blink":
            truth[a:b, eyes[0]] = truth[a:b, eyes[1]] = [0.5, 1.0, 1.0, 0.67, 0.33]
    return truth, eyes, segment_labels(), np.ones(FRAMES, bool)


def test_false_blinks_on_a_stream_with_known_false_blinks():
    from harness.video.blinks import score_blinks, summarize_blinks
    truth, eyes, labels, ok = _blink_truth()
    out = truth.copy()
    out[[10, 20, 60, 61, 90, 140], eyes[1]] = 0.7     # frame 10, 20: calibration frames, not counted
    out[[111, 112], eyes[0]] = 0.5                    # not above 0.5: no false blink
    s = score_blinks(truth, out, ok, labels, eyes, calibrate=lambda x: x)
    assert (s["counted"], s["false"]) == (110, 4)     # 120 frames after calibration, 10 of them blinks
    assert s["false_by_segment"]["smile"] == [2, 20] and s["false_by_segment"]["jaw"] == [1, 20]
    fig = summarize_blinks([s, s])
    assert fig["false_blink_rate"] == pytest.approx(4 / 110) and fig["passed"]["false_blink_rate"] is False
    assert fig["blink_cal"] == 1.0 and fig["blinks"] == 8 and fig["rest_jitter_ratio"] == 1.0   # frame 140: rest
    lost = ok.copy()
    lost[100:] = False                                # untracked frames count for nothing
    assert score_blinks(truth, out, lost, labels, eyes, calibrate=lambda x: x)["counted"] == 65   # 30-99, a blink


def test_a_calibration_that_maps_everything_to_one_is_caught():
    from harness.report.video import tables
    from harness.video.blinks import score_blinks, summarize_blinks
    truth, eyes, labels, ok = _blink_truth()
    unc = 0.2 + 0.15 * truth + np.random.default_rng(1).normal(0, 0.002, truth.shape)
    fig = summarize_blinks([score_blinks(truth, unc, ok, labels, eyes, calibrate=np.ones_like)])
    assert fig["blink_cal"] == 1.0 and fig["passed"]["blink_cal"]           # the peak alone looks perfect
    assert fig["false_blink_rate"] == 1.0 and not fig["passed"]["false_blink_rate"]
    assert fig["rest_jitter_cal"] == 0.0
    loud = summarize_blinks([score_blinks(truth, unc, ok, labels, eyes, calibrate=lambda x: 3 * x)])
    assert loud["rest_jitter_ratio"] == pytest.approx(3.0) and not loud["passed"]["rest_jitter_ratio"]
    rows = tables({"video": {"blinks": fig | {"status": "ok", "sequences": ["x"], "seeds": [100]}}})[0][2]
    assert [r[-1] for r in rows] == ["PASS", "FAIL", "PASS"] and rows[1][2] == "100.0 % (110/110)"


def test_the_eye_ceiling_turns_a_raised_reading_into_a_false_blink():
    from harness.video.blinks import calibrator, score_blinks, summarize_blinks
    truth, eyes, labels, ok = _blink_truth()
    unc = np.full_like(truth, 0.01)
    unc[:, eyes] = 0.1 + 0.25 * truth[:, eyes]        # a closed eye reads 0.35
    unc[labels == "turn", eyes[0]] = 0.3              # the turned head's eye reads 0.3: no blink, above the ceiling
    fig = summarize_blinks([score_blinks(truth, unc, ok, labels, eyes, calibrate=calibrator(0))])
    assert fig["blink_cal"] == 1.0 and fig["blink_uncal"] == pytest.approx(0.35)
    assert fig["false_blinks"] == 25 == fig["false_by_segment"]["turn"][0] and fig["false_blinks_uncal"] == 0


def test_blink_table_and_choice_on_the_expression_sequences(monkeypatch):
    """The plumbing, with a tracker that reads the truth's geometry: no renders, no model."""
    import harness.video.temporal as temporal
    from harness.report.video import BLINK_CHOICE_HEADER, blink_choice_rows, tables
    from harness.video import blinks
    from harness.video.loop import FrameResult
    seq = blinks.expression_sequence(101)
    assert seq.name == "expressions-offset-test101" and seq.rest_offset and len(seq) == blinks.FRAMES
    e = blendshape_names().index("eyeBlinkLeft")
    assert np.flatnonzero(seq.coeffs[:, e] >= 0.8).tolist() == [46, 47, 118, 119]
    assert blinks.render_key(seq) != blinks.render_key(blinks.expression_sequence(101, "val"))
    monkeypatch.setattr(temporal, "sequence_frames", lambda s, key=None: s.geometry_coeffs)   # "frames"
    monkeypatch.setattr(blinks, "HELD_OUT", {"split": "test", "seeds": (100, 101), "quick_seeds": (101,)})
    lm = np.arange(478 * 3, dtype=np.float64).reshape(478, 3)
    make = lambda fps: lambda f: FrameResult(0, True, "tracked", track=1, raw_landmarks=lm, raw_scores=f)  # noqa: E731
    doc = blinks.blink_table(make, "stub", quick=True)
    assert doc["seeds"] == [101] and doc["held_out"] and doc["false_blink_rate"] == 0.0 and doc["counted_frames"] == 110
    assert doc["blink_cal"] > 0.95 and doc["passed"]["blink_cal"] and doc["false_blinks_uncal"] == 0
    t = tables({"video": {"blinks": doc | {"blink_cal": 0.5, "passed": doc["passed"] | {"blink_cal": False}}}})
    assert len(t) == 1 and "expressions-offset-test101" in t[0][3] and t[0][2][0][-1] == "FAIL"
    choice = {"candidates": [doc | {"dead_zone": 0.0}, doc | {"dead_zone": 1.0}], "chosen": 0.0}
    assert [r[-1] for r in blink_choice_rows(choice)] == ["yes", ""] and len(BLINK_CHOICE_HEADER) == 6
    assert tables({"video": {"blinks": {"status": "failed", "reason": "boom"}}})[0][2][0][1] == "failed: boom"


def test_lag_from_cross_correlation():
    t = np.r_[np.zeros(20), np.linspace(0, 1, 10), np.ones(20)]
    assert lag_frames(t, t) == pytest.approx(0, abs=0.05)
    late = np.r_[np.zeros(2), t[:-2]]
    assert lag_frames(late, t) == pytest.approx(2, abs=0.2)


def test_defaults_are_the_committed_sweep_choice():
    from models.paths import REPO_ROOT
    chosen = json.loads((REPO_ROOT / "docs" / "results" / "video" / "sweep.json").read_text())["chosen"]
    assert chosen == DEFAULTS.to_dict()


def _frames(n=4):
    import skimage.data
    img = skimage.data.astronaut()[:384, 48:432]
    return [np.ascontiguousarray(np.roll(img, i, axis=1)) for i in range(n)]


def test_video_files_and_frame_folders(tmp_path):
    from models.landmarks.video import write_frames_dir, write_mp4
    frames = np.stack(_frames(6))
    write_mp4(frames, tmp_path / "a.mp4", 30)
    src = open_frames(tmp_path / "a.mp4")
    assert src.fps == pytest.approx(30) and len(list(src.frames)) == 6
    write_frames_dir(frames[:3], tmp_path / "f")
    assert len(list(open_frames(tmp_path / "f").frames)) == 3
    data = (tmp_path / "a.mp4").read_bytes()
    (tmp_path / "cut.mp4").write_bytes(data[: len(data) // 2])
    (tmp_path / "empty.mp4").write_bytes(b"")
    (tmp_path / "text.mp4").write_bytes(b"not a video at all" * 100)
    for name in ("cut.mp4", "empty.mp4", "text.mp4", "missing.mp4"):
        with pytest.raises(BadInput, match=name):
            list(open_frames(tmp_path / name).frames)
    (tmp_path / "nothing").mkdir()
    with pytest.raises(BadInput, match="no frames"):
        open_frames(tmp_path / "nothing")


class _Boxes:
    """A detector stub: a fixed box for frames whose index is in ``on``."""

    def __init__(self, on):
        self.on, self.calls = set(on), 0

    def __call__(self, img):
        self.calls += 1
        return [((130.0, 60.0, 260.0, 190.0), 1.0)] if (self.calls - 1) in self.on or not self.on else []


def test_tracker_detects_then_tracks_one_pass_a_frame():
    from harness.pipeline import Stage
    stage, calls = Stage("landmarks"), []            # the shipped models: random tiny ones lose any face
    lm = lambda x: calls.append(1) or stage(x)  # noqa: E731
    tr = VideoTracker(lm, Stage("blendshapes"), _Boxes([]), filter_cfg=DEFAULTS)
    res = [tr(f) for f in _frames(4)]
    assert res[0].source == "detected" and res[0].track == 1
    tracked = [r for r in res[1:] if r.source == "tracked"]
    for r in res:
        if r.face:
            assert r.landmarks.shape == (478, 3) and r.scores.shape == (52,) and 0 <= r.scores.min() <= r.scores.max() <= 1
    assert len(calls) == 2 + len(tracked) + 2 * sum(r.source == "detected" for r in res[1:])
    assert res[0].to_json(tr.names, 30.0)["source"] == "detected"


def test_tracker_without_a_face_reports_none():
    from harness.pipeline import Stage
    det = _Boxes([99])
    tr = VideoTracker(Stage(TINY[0]), Stage(TINY[1]), det)
    res = [tr(f) for f in _frames(3)]
    assert [r.source for r in res] == ["none"] * 3 and det.calls == 3
    assert res[0].to_json(tr.names, 30.0) == {"frame": 0, "time_s": 0.0, "face": False, "source": "none",
                                             "ms": {k: round(v, 3) for k, v in res[0].ms.items()}}


def test_run_video_json_lines_and_bad_video(tmp_path, capsys):
    from models.landmarks.video import write_frames_dir, write_mp4
    frames = np.stack(_frames(3))
    write_frames_dir(frames, tmp_path / "frames")
    assert main(["run", str(tmp_path / "frames"), "--json", "--landmarks", TINY[0], "--blendshapes", TINY[1],
                 "--filter", "none"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    docs = [json.loads(x) for x in lines]
    assert [d["frame"] for d in docs] == [0, 1, 2] and all("source" in d for d in docs)
    write_mp4(frames, tmp_path / "v.mp4", 30)
    data = (tmp_path / "v.mp4").read_bytes()
    (tmp_path / "bad.mp4").write_bytes(data[: len(data) // 3])
    assert main(["run", str(tmp_path / "bad.mp4"), "--landmarks", TINY[0], "--blendshapes", TINY[1]]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "bad.mp4" in err[0]
    with pytest.raises(SystemExit) as e:
        main(["run", str(tmp_path / "frames"), "--filter", "kalman"])
    assert e.value.code == 2


def test_video_report_tables_render():
    from harness.report.video import tables, trace_png
    row = {"pipeline": "torch.fp32", "status": "ok", "jitter_lm": 0.3, "jitter_coef": 0.004, "added_lag_lm": 0.0,
           "added_lag_lm_max": 0.0, "added_lag_coef": 0.0, "added_lag_coef_max": 0.0, "lag_lm": 0.1, "lag_coef": 0.0,
           "mne": 1.6, "coef_mae": 0.05, "blink_peak": 0.3, "tracked": 1.0, "jitter_lm_truth": 0.02,
           "jitter_coef_truth": 0.0}
    video = {"rows": [row | {"filter": "none"}, row | {"filter": "one-euro", "jitter_lm": 0.05, "jitter_coef": 0.001,
                                                         "added_lag_lm_max": 0.5, "mne": 1.65}],
             "traces": {"coefficient": "jawOpen", "sequences": {"still-test0": {"truth": [0.0] * 5, "raw": [0.01] * 5,
                                                                                "one-euro": [0.01] * 5}}}}
    t = tables({"video": video})
    assert len(t) == 2 and t[1][2][0][-1] == "PASS"
    assert trace_png({"video": video})[:4] == b"\x89PNG"
    assert tables({}) == []


def test_a_face_that_vanishes_inside_the_frame_is_lost_and_found_again():
    from harness.pipeline import Stage
    frames = _frames(3)
    grey = np.full_like(frames[0], 128)
    det = _Boxes([0])                        # only the first call finds the face
    tr = VideoTracker(Stage("landmarks"), Stage("blendshapes"), det)
    res = [tr(f) for f in (frames[0], frames[1], grey, grey, frames[2])]
    assert [r.source for r in res[:2]] == ["detected", "tracked"]
    assert res[2].lost and not res[2].face and res[3].source == "none"
    det.on, det.calls = set(), 0             # the face is back: the detector finds it
    assert tr(frames[2]).source == "detected" and tr.tracks == 2


def test_appearance_check_thumbnails():
    from harness.video.loop import MIN_NCC, _thumbnail
    a = np.asarray(_frames(1)[0][:256, :256], np.float32)[None] / 255
    b = np.roll(a, 2, axis=2)
    other = np.random.default_rng(0).uniform(0, 1, a.shape).astype(np.float32)
    assert np.mean(_thumbnail(a) * _thumbnail(a)) == pytest.approx(1, abs=1e-5)
    assert np.mean(_thumbnail(a) * _thumbnail(b)) > 0.9 > MIN_NCC > np.mean(_thumbnail(a) * _thumbnail(other))


def test_detector_choice():
    from harness.video.loop import default_detector
    _, margin, name = default_detector("haar")
    assert name == "opencv-haar-frontalface" and margin > 1
    with pytest.raises(BadInput, match="--detector"):
        default_detector("bogus")
    from harness.video.loop import project_detector
    if project_detector() is not None:                 # shipped weights whose card meets the picture bar
        assert default_detector()[2] == "blendbench detector"
    if project_detector() is None:                     # task detector without shipped weights
        assert "no shipped weights" in default_detector()[2]
        with pytest.raises(BadInput, match="--detector project"):
            default_detector("project")


def test_video_pipelines_pair_our_variants_not_an_imported_release(tmp_path):
    from harness.video.bench import pipelines_for
    entry = lambda model, prec, **kw: {"name": f"{model}.tflite.{prec}", "model": model, "format": "tflite",  # noqa: E731
                                       "precision": prec, "path": f"{model}/{prec}.tflite", **kw}
    variants = [entry("landmarks", "fp16"), entry("blendshapes", "fp16"),
                entry("landmarks", "fp16", release="mediapipe", adapter={"name": "x"}),
                entry("blendshapes", "fp16", release="mediapipe", adapter={"name": "y"})]
    (tmp_path / "manifest.json").write_text(json.dumps({"variants": variants}))
    from unittest import mock
    with mock.patch("quantization.manifest.load_manifest", lambda d: {"variants": variants}):
        pipes = pipelines_for(tmp_path)
    fp16 = [p for p in pipes if p["pipeline"] == "tflite.fp16"]
    assert len(fp16) == 1 and fp16[0]["landmarks"].endswith("landmarks/fp16.tflite")


def test_video_loop_reads_another_landmark_file_through_the_definition_adapter(tmp_path, capsys):
    """MediaPipe's landmark file in the video loop: through its import adapter, and its points through a definition
    adapter before our blendshape model (``none``: without, and the warning), as on a picture."""
    from harness.imports.baselines import locate
    from models.blendshapes.definition import DefinitionAdapter
    from models.landmarks.video import write_frames_dir
    found = locate()
    if not found.ok:
        pytest.skip(found.reason)                       # MediaPipe's files not fetched
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 256, (64, 146, 2))
    shifted = DefinitionAdapter("offset", source="test").fit(pts, pts + rng.normal(0, 4, (146, 2)))  # per point
    shifted.save(tmp_path / "shift.npz")
    write_frames_dir(np.stack(_frames(2)), tmp_path / "frames")
    scores = {}
    for how in ("none", str(tmp_path / "shift.npz")):
        assert main(["run", str(tmp_path / "frames"), "--json", "--landmarks", str(found.path("landmarks")),
                     "--blendshapes", "blendshapes", "--filter", "none", "--definition-adapter", how]) == 0
        out = capsys.readouterr()
        docs = [json.loads(x) for x in out.out.strip().splitlines()]
        assert docs[0]["face"], docs[0]
        scores[how] = np.array(list(docs[-1]["blendshapes"].values()))
        assert ("r = 0.24" in out.err) == (how == "none")
    assert not np.allclose(scores["none"], scores[str(tmp_path / "shift.npz")])
