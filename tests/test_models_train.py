"""Pose networks on a tiny synthetic BOP dataset: shapes, overfitting, checkpoints, resume, CLI, no attack metadata."""
import json
import pickle
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
import synthetic_bop  # noqa: E402
from model_helpers import batch as _batch, settings as _settings  # noqa: E402

from posepoison.models import cli, data, densefusion, infer, keypoints, posediffusion, predict, pvnet, train as T  # noqa: E402
from posepoison.core import bop  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return synthetic_bop.build_dataset(tmp_path_factory.mktemp("syn") / "ds", n_frames=16, seed=0)


def test_dataset_sample_is_consistent(dataset, tmp_path):
    s = _settings(dataset, tmp_path, "pvnet")
    b, refs, geom = _batch(s, dataset, 4)
    assert b["rgb"].shape == (4, 3, 64, 64) and b["rgb"].dtype == torch.uint8
    assert b["vectors"].shape == (4, 18, 64, 64) and b["points_mm"].shape == (4, 100, 3)
    for i in range(4):
        # depth points lie on the posed model surface (within a few mm of splatting error)
        pts = b["points_mm"][i].numpy().astype(np.float64)
        dense = keypoints.sample_surface_points(*bop.read_model(dataset / "models", 1)[:2], 20000, np.random.default_rng(0))
        posed = dense @ refs[i].R.T + refs[i].t_mm
        from scipy.spatial import cKDTree
        assert np.median(cKDTree(posed).query(pts)[0]) < 2.0
        # the centre keypoint projects inside the crop mask region and `choose` points land on mask pixels
        m = b["mask"][i].numpy().reshape(-1)
        assert m[b["choose"][i].numpy()].mean() > 0.95
        c = np.rint(b["kp2d"][i, 8].numpy()).astype(int)
        assert 0 <= c[0] < 64 and 0 <= c[1] < 64


def test_crop_scale_sets_the_context_around_the_object(dataset, tmp_path):
    """The crop side is crop_scale times the visible mask's longer bbox side: the mask's bbox fills 1/scale of it."""
    for scale in (1.3, 2.0):
        s = _settings(dataset, tmp_path, "densefusion", crop_scale=scale)
        b, _, _ = _batch(s, dataset, 4)
        for m in b["mask"].numpy().astype(bool):
            ys, xs = np.nonzero(m)
            longer = max(xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)
            assert abs(longer / 64 - 1 / scale) < 0.05, (scale, longer)


def test_crop_scale_out_of_range_is_refused(dataset, tmp_path):
    with pytest.raises(ValueError, match="crop-scale"):
        _settings(dataset, tmp_path, "pvnet", crop_scale=0.8).validate()


def test_keypoints_cached_on_disk(dataset, tmp_path):
    keypoints._MEMO.clear()
    g1 = keypoints.object_geometry(dataset / "models", 1, 500, cache_dir=tmp_path)
    assert (tmp_path / "keypoints_obj_000001.npy").exists()
    keypoints._MEMO.clear()
    g2 = keypoints.object_geometry(dataset / "models", 1, 500, cache_dir=tmp_path)
    assert np.array_equal(g1.keypoints_mm, g2.keypoints_mm) and g1.keypoints_mm.shape == (9, 3)


def test_forward_shapes_and_dtypes():
    net = pvnet.PVNet(width=8)
    seg, vec = net(torch.zeros(2, 3, 64, 64, dtype=torch.uint8))
    assert seg.shape == (2, 2, 64, 64) and vec.shape == (2, 18, 64, 64) and seg.dtype == torch.float32
    df = densefusion.DenseFusion(emb=8, width=16)
    q, t, c = df(torch.zeros(3, 3, 64, 64, dtype=torch.uint8), torch.rand(3, 50, 3) * 100 + 400,
                 torch.randint(0, 64 * 64, (3, 50)))
    assert q.shape == (3, 50, 4) and t.shape == (3, 50, 3) and c.shape == (3, 50)
    assert torch.allclose(q.norm(dim=-1), torch.ones(3, 50), atol=1e-5) and bool(((c > 0) & (c < 1)).all())
    pd = posediffusion.PoseDiffusion(width=8)
    feat = pd(torch.zeros(2, 3, 64, 64, dtype=torch.uint8))
    x0 = pd.denoise(torch.randn(2, 9), torch.rand(2), feat)
    assert feat.shape == (2, 256) and x0.shape == (2, 9) and x0.dtype == torch.float32
    codes = pd.sample(feat, n_chains=3, n_steps=4, generator=torch.Generator().manual_seed(0))
    assert codes.shape == (2, 3, 9) and bool(torch.isfinite(codes).all())


def test_refiner_starts_as_identity_and_keeps_shapes(dataset, tmp_path):
    """A new refiner applies the identity correction: estimate() returns the estimator's most confident pose."""
    s = _settings(dataset, tmp_path, "densefusion", augment=False, refine_iters=2)
    b, _, _ = _batch(s, dataset, 4)
    net = T.build_model(s).eval()
    with torch.no_grad():
        q, t, c, ce = net(b["rgb"], b["points_mm"], b["choose"], with_features=True)
        steps = net.refine(b["points_mm"], ce, *densefusion.most_confident(q, t, c)[:2])
        R0, t0, s0 = densefusion.best_pose(q, t, c, b["keypoints_mm"][:, -1])
        R1, t1, s1 = densefusion.estimate(net, b["rgb"], b["points_mm"], b["choose"], b["keypoints_mm"][:, -1])
    assert ce.shape == (4, 8, 100) and len(steps) == 2 and steps[-1][0].shape == (4, 4) and steps[-1][1].shape == (4, 3)
    assert torch.allclose(R0, R1, atol=1e-5) and torch.allclose(t0, t1, atol=1e-3) and torch.equal(s0, s1)


@pytest.mark.parametrize("model", ["pvnet", "densefusion", "posediffusion"])
def test_bf16_training_loss_matches_fp32(dataset, tmp_path, model):
    """bf16 autocast changes the forward pass's rounding, not what is computed: same weights, loss within 3 %."""
    s = _settings(dataset, tmp_path, model, augment=False, precision="fp32")
    b, _, _ = _batch(s, dataset, 8)
    net = T.build_model(s)
    loss32, _ = T.batch_loss(model, net, b, "fp32")
    net_cl = T.build_model(T.TrainSettings(**{**s.__dict__, "precision": "bf16"}))
    loss16, _ = T.batch_loss(model, net_cl, b, "bf16")
    assert loss16.dtype == torch.float32 and abs(loss16.item() / loss32.item() - 1) < 0.03, (loss16.item(), loss32.item())


def test_settings_of_older_runs_mean_fp32_without_refiner(dataset, tmp_path):
    d = {k: v for k, v in _settings(dataset, tmp_path, "densefusion").__dict__.items()
         if k not in ("precision", "refine_iters")}
    old = T.TrainSettings.from_dict(d)
    assert old.precision == "fp32" and old.refine_iters == 0
    new = _settings(dataset, tmp_path, "densefusion").resolved()
    assert new.precision in ("fp32", "bf16") and new.refine_iters == 2
    with pytest.raises(ValueError, match="precision"):
        _settings(dataset, tmp_path, "pvnet", precision="fp16").validate()


def test_dataset_never_reads_scene_attack(dataset, tmp_path, monkeypatch):
    # the fixture's scene_attack.json is garbage; also fail loudly if anything opens it
    real_open, real_read = open, Path.read_text

    def guard(p):
        if "scene_attack" in str(p):
            raise AssertionError(f"training code opened {p}")

    monkeypatch.setattr("builtins.open", lambda f, *a, **k: (guard(f), real_open(f, *a, **k))[1])
    monkeypatch.setattr(Path, "read_text", lambda self, *a, **k: (guard(self), real_read(self, *a, **k))[1])
    s = _settings(dataset, tmp_path, "densefusion", epochs=1)
    b, refs, _ = _batch(s, dataset, 4)
    assert len(refs) == 4 and b["R"].shape == (4, 3, 3)
    T.train(s, progress=False, log=lambda *_: None)


def _state_equal(a, b):
    return all(torch.equal(a[k], b[k]) for k in a) and a.keys() == b.keys()


@pytest.mark.slow
@pytest.mark.parametrize("model", ["densefusion", "pvnet", "posediffusion"])
def test_resume_is_bit_identical(dataset, tmp_path, model):
    quiet = dict(progress=False, log=lambda *_: None)
    s_full = _settings(dataset, tmp_path / "a", model, epochs=2)
    h_full = T.train(s_full, **quiet)
    s_half = _settings(dataset, tmp_path / "b", model, epochs=1)
    T.train(s_half, **quiet)
    s_rest = _settings(dataset, tmp_path / "b", model, epochs=2)
    h_rest = T.train(s_rest, resume=True, **quiet)
    a, b = T.load_checkpoint(tmp_path / "a" / "run"), T.load_checkpoint(tmp_path / "b" / "run" / "last.pt")
    assert _state_equal(a["model"], b["model"])
    assert json.dumps(h_full[-1]["val"]) == json.dumps(h_rest[-1]["val"]) and h_full[-1]["loss"] == h_rest[-1]["loss"]
    # a loaded checkpoint predicts exactly what the trained model predicts
    kind, net, s, geom = T.model_from_checkpoint(a)
    _, net2, _, _ = T.model_from_checkpoint(b)
    batch, _, _ = _batch(s, dataset, 4)
    with torch.no_grad():
        o1 = net(batch["rgb"]) if kind != "densefusion" else net(batch["rgb"], batch["points_mm"], batch["choose"])
        o2 = net2(batch["rgb"]) if kind != "densefusion" else net2(batch["rgb"], batch["points_mm"], batch["choose"])
    assert all(torch.equal(x, y) for x, y in zip(o1, o2))
    # every frame, None (no detection: PVNet after 2 tiny epochs finds the object in 1 or 2 of the 16) included
    refs = data.index_frames(s.data)
    p1, p2 = ([infer.predict_frame(kind, n, r, data.load_frame(r), geom, s.crop_size, s.n_points, s.seed) for r in refs]
              for n in (net, net2))
    # (in fp32, on CPUs without bf16, the tiny PVNet may detect none: the network outputs above are compared anyway)
    assert [p is None for p in p1] == [p is None for p in p2]
    assert model == "pvnet" or sum(p is not None for p in p1) >= 1
    assert all(np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]
               for a, b in zip(p1, p2) if a is not None)
    settings = json.loads((tmp_path / "a" / "run" / "settings.json").read_text())
    assert settings["seed"] == 0 and settings["model"] == model
    assert settings["precision"] == T.resolve_precision("auto")  # what the run used, not "auto"


def test_weight_average_is_the_exponential_moving_average_of_weights_and_batchnorm_statistics():
    net = torch.nn.Sequential(torch.nn.Linear(2, 3), torch.nn.BatchNorm1d(3))
    avg = T.weight_average(net, 0.9, None, "x")
    seen = []
    for k in range(4):  # the network's weights at four optimiser steps
        with torch.no_grad():
            for p in list(net.parameters()) + [net[1].running_mean, net[1].running_var]:
                p.fill_(float(k + 1))
        seen.append(float(k + 1))
        avg.update_parameters(net)
    want = seen[0]  # the first update copies, then avg = d avg + (1 - d) w with d = min(0.9, (1 + n) / (10 + n))
    for n, w in enumerate(seen[1:], start=1):
        d = min(0.9, (1 + n) / (10 + n))
        want = d * want + (1 - d) * w
    assert T.ema_decay_at(0.9, 1) == 2 / 11 and T.ema_decay_at(0.9, 10 ** 6) == 0.9
    for t in list(avg.module.parameters()) + [avg.module[1].running_mean, avg.module[1].running_var]:
        assert torch.allclose(t, torch.full_like(t, want), atol=1e-6), (t, want)
    assert T.weight_average(net, 0.0, None, "x") is None


@pytest.mark.slow
def test_ema_run_predicts_with_the_average_and_trains_as_without_it(dataset, tmp_path):
    """--ema leaves the optimiser's path as it is (the trained weights equal a run without it, bit for bit), saves
    and validates the average, and resumes exactly."""
    quiet = dict(progress=False, log=lambda *_: None)
    T.train(_settings(dataset, tmp_path / "p", "densefusion", epochs=2), **quiet)
    plain = T.load_checkpoint(tmp_path / "p" / "run")
    h_full = T.train(_settings(dataset, tmp_path / "a", "densefusion", epochs=2, ema=0.9), **quiet)
    full = T.load_checkpoint(tmp_path / "a" / "run")
    assert _state_equal(full["trained_model"], plain["model"]) and "trained_model" not in plain
    assert not _state_equal(full["model"], plain["model"])  # the average, not the last step
    assert full["settings"]["ema"] == 0.9 and plain["settings"]["ema"] == 0.0
    T.train(_settings(dataset, tmp_path / "b", "densefusion", epochs=1, ema=0.9), **quiet)
    h_rest = T.train(_settings(dataset, tmp_path / "b", "densefusion", epochs=2, ema=0.9), resume=True, **quiet)
    rest = T.load_checkpoint(tmp_path / "b" / "run")
    assert _state_equal(rest["model"], full["model"]) and _state_equal(rest["trained_model"], full["trained_model"])
    assert json.dumps(h_full[-1]["val"]) == json.dumps(h_rest[-1]["val"])
    # what predict-pose loads is the average
    _, net, _, _ = T.model_from_checkpoint(full)
    assert _state_equal(net.state_dict(), full["model"])
    with pytest.raises(ValueError, match="--ema"):
        _settings(dataset, tmp_path / "c", "densefusion", ema=1.0).validate()


class _Evil:
    def __reduce__(self):
        return (print, ("this must never run",))


def test_checkpoint_with_pickled_object_is_refused(tmp_path):
    p = tmp_path / "evil.pt"
    torch.save({"format": T.CKPT_FORMAT, "model": {}, "payload": _Evil()}, p)
    with pytest.raises(ValueError, match="refused"):
        T.load_checkpoint(p)
    q = tmp_path / "plain.pkl"
    q.write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(ValueError):
        T.load_checkpoint(q)


@pytest.mark.slow
def test_cli_train_and_predict_write_bop_csv(dataset, tmp_path):
    run = tmp_path / "run"
    assert cli.train_main(["--model", "densefusion", "--data", str(dataset / "train"), "--epochs", "1", "--out", str(run),
                           "--workers", "0", "--crop-size", "64", "--width", "8", "--n-points", "100",
                           "--crop-scale", "1.6"]) == 0
    assert (run / "last.pt").exists() and json.loads((run / "settings.json").read_text())["crop_scale"] == 1.6
    csv = tmp_path / "pred.csv"
    assert cli.predict_main(["--ckpt", str(run), "--data", str(dataset / "train"), "--out", str(csv)]) == 0
    est = bop.read_results_csv(csv)
    assert len(est) == 16 and {e.scene_id for e in est} == {0} and {e.obj_id for e in est} == {1}
    assert all(np.isclose(np.linalg.det(e.R), 1.0, atol=1e-4) and e.time_s > 0 for e in est)
    # predict-pose crops as the network was trained (the checkpoint's crop scale), not with the default
    kind, net, s, geom = T.model_from_checkpoint(T.load_checkpoint(run))
    ref = data.index_frames([dataset / "train"])[0]
    e0 = next(e for e in est if e.im_id == ref.im_id)
    at = lambda scale: infer.predict_frame(kind, net, ref, data.load_frame(ref), geom, s.crop_size, s.n_points, s.seed,
                                           crop_scale=scale)[1]
    assert np.abs(at(1.6) - e0.t_mm).max() < 1e-3 < np.abs(at(data.BOX_SCALE) - e0.t_mm).max()
    # --refine icp pulls the (one-epoch, poor) poses onto the depth: the translation error falls on average
    csv_icp = tmp_path / "pred_icp.csv"
    assert cli.predict_main(["--ckpt", str(run), "--data", str(dataset / "train"), "--out", str(csv_icp),
                             "--refine", "icp"]) == 0
    gt = {(r.scene_id, r.im_id): r.t_mm for r in data.index_frames([dataset / "train"])}
    t_err = lambda rows: np.mean([np.linalg.norm(e.t_mm - gt[(e.scene_id, e.im_id)]) for e in rows])
    est_icp = bop.read_results_csv(csv_icp)
    assert len(est_icp) == 16 and t_err(est_icp) < 0.7 * t_err(est), (t_err(est_icp), t_err(est))


@pytest.mark.parametrize("argv", [
    ["--model", "posenet", "--data", ".", "--epochs", "1", "--out", "x"],
    ["--model", "pvnet", "--data", "/does/not/exist", "--epochs", "1", "--out", "x"],
    ["--model", "pvnet", "--data", ".", "--epochs", "0", "--out", "x"],
])
def test_train_cli_bad_input_exits_2(argv, capsys):
    with pytest.raises(SystemExit) as e:
        cli.train_main(argv)
    assert e.value.code == 2 and "error" in capsys.readouterr().err


def _exit_2(main, argv, capsys, *phrases, absent=()):
    """Run a console entry point that must refuse: exit code 2, `prog: error:` and each phrase in stderr."""
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert e.value.code == 2 and ": error: " in err, err
    assert all(p in err for p in phrases) and not any(p in err for p in absent), err
    return err


TINY = ["--workers", "0", "--crop-size", "64", "--width", "8", "--n-points", "100", "--epochs", "1"]


@pytest.fixture(scope="module")
def tiny_run(dataset, tmp_path_factory):
    """A one-epoch DenseFusion run: (run folder, its checkpoint dict)."""
    s = _settings(dataset, tmp_path_factory.mktemp("tiny"), "densefusion", epochs=1)
    T.train(s, progress=False, log=lambda *_: None)
    return Path(s.out), T.load_checkpoint(s.out)


def _files(root):
    return {p: p.read_bytes() for p in sorted(Path(root).rglob("*")) if p.is_file()}


def test_train_refuses_an_existing_run_without_resume(dataset, tiny_run, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(tiny_run[0], run)
    before = _files(run)
    for model in ("densefusion", "pvnet"):  # the same kind or another one: both would replace last.pt
        _exit_2(cli.train_main, ["--model", model, "--data", dataset / "train", "--out", run, *TINY], capsys,
                "already holds a run", "last.pt", "--resume", "another --out")
    assert _files(run) == before  # checkpoints, log and settings untouched


def test_train_refuses_out_inside_a_dataset_or_a_file(dataset, tmp_path, capsys):
    before = _files(dataset)
    for out in (dataset, dataset / "train" / "run", dataset / "train" / "000000"):
        _exit_2(cli.train_main, ["--model", "pvnet", "--data", dataset / "train", "--out", out, *TINY], capsys,
                f"--out {out} lies in", "pass another --out")
    assert _files(dataset) == before  # nothing dropped into the dataset
    f = tmp_path / "notes.txt"
    f.write_text("x")
    _exit_2(cli.train_main, ["--model", "pvnet", "--data", dataset / "train", "--out", f, *TINY], capsys,
            f"--out {f} is a file", "pass a folder")
    _exit_2(cli.train_main, ["--model", "pvnet", "--data", dataset / "train", "--out", f / "run", *TINY], capsys,
            f"--out {f / 'run'} cannot be created", "choose a writable folder")


def test_train_refuses_scene_gt_holding_a_list(dataset, tmp_path, capsys):
    scene = tmp_path / "ds" / "train" / "000000"
    shutil.copytree(dataset / "models", tmp_path / "ds" / "models")
    scene.mkdir(parents=True)
    shutil.copy(dataset / "train" / "000000" / "scene_camera.json", scene)
    gt = bop.load_json(dataset / "train" / "000000" / "scene_gt.json")
    (scene / "scene_gt.json").write_text(json.dumps([gt[k][0] for k in sorted(gt, key=int)]))
    _exit_2(cli.train_main, ["--model", "pvnet", "--data", scene.parent, "--out", tmp_path / "run", *TINY], capsys,
            f"{scene / 'scene_gt.json'} holds a JSON list, not an object keyed by image id", "cam_R_m2c",
            "repair the file or re-render")


def test_predict_cli_bad_checkpoint_exits_2(tmp_path, capsys):
    (tmp_path / "last.pt").write_bytes(b"not a checkpoint")
    _exit_2(cli.predict_main, ["--ckpt", tmp_path, "--data", tmp_path, "--out", tmp_path / "p.csv"], capsys,
            "not a PyTorch checkpoint", absent=["refused"])


def test_predict_tells_empty_truncated_and_unsafe_checkpoints_apart(dataset, tiny_run, tmp_path, capsys):
    whole = (tiny_run[0] / "last.pt").read_bytes()
    cases = {"empty.pt": (b"", "is empty (0 bytes)"),
             "cut.pt": (whole[:len(whole) // 2], "is truncated or damaged")}
    for name, (content, phrase) in cases.items():
        (tmp_path / name).write_bytes(content)
        _exit_2(cli.predict_main, ["--ckpt", tmp_path / name, "--data", dataset / "train", "--out", tmp_path / "p.csv"],
                capsys, phrase, "retrain the run or copy the checkpoint again", absent=["refused"])
    torch.save({"format": T.CKPT_FORMAT, "model": {}, "payload": _Evil()}, tmp_path / "evil.pt")
    err = _exit_2(cli.predict_main, ["--ckpt", tmp_path / "evil.pt", "--data", dataset / "train", "--out",
                                     tmp_path / "p.csv"], capsys, "refused to load", "pickled Python objects")
    # one plain, complete sentence: no terminal escape codes, ends with its fix
    assert "\x1b" not in err and err.rstrip().endswith("use only checkpoints written by train-pose"), repr(err)
    assert not (tmp_path / "p.csv").exists()


def test_predict_refuses_weights_of_another_kind_and_unknown_kinds(dataset, tiny_run, tmp_path, capsys):
    ck = dict(tiny_run[1])
    swapped = dict(ck, model=pvnet.PVNet(width=8).state_dict())  # PVNet weights in a DenseFusion checkpoint
    torch.save(swapped, tmp_path / "swapped.pt")
    _exit_2(cli.predict_main, ["--ckpt", tmp_path / "swapped.pt", "--data", dataset / "train", "--out",
                               tmp_path / "p.csv"], capsys, "weights do not fit the densefusion network", "missing",
            "use the run's own last.pt or retrain")
    torch.save(dict(ck, settings=dict(ck["settings"], model="posenet")), tmp_path / "kind.pt")
    _exit_2(cli.predict_main, ["--ckpt", tmp_path / "kind.pt", "--data", dataset / "train", "--out",
                               tmp_path / "p.csv"], capsys, "model kind 'posenet'", "pvnet, densefusion, posediffusion")
    assert not (tmp_path / "p.csv").exists()


def test_predict_cli_refuses_bad_icp_turns_before_predicting(dataset, tiny_run, tmp_path, capsys):
    base = ["--ckpt", tiny_run[0], "--data", dataset / "train", "--out", tmp_path / "p.csv"]
    _exit_2(cli.predict_main, base + ["--icp-turns", "4"], capsys, "--icp-turns 4", "add --refine icp")
    _exit_2(cli.predict_main, base + ["--refine", "icp", "--icp-turns", "0"], capsys, "whole number >= 1")
    _exit_2(cli.predict_main, base + ["--refine", "icp", "--icp-turns", "4", "--icp-axis", "0,0"], capsys,
            "--icp-axis expects x,y,z")
    _exit_2(cli.predict_main, base + ["--refine", "icp", "--icp-turns", "4", "--icp-axis", "0,0,0"], capsys,
            "non-zero model-frame direction")
    assert not (tmp_path / "p.csv").exists()


def test_predict_refine_iters_sets_the_learnt_refiners_count(dataset, tiny_run, tmp_path, capsys):
    """--refine-iters N applies DenseFusion's refiner N times instead of the trained 2: 2 gives the default's
    poses to the bit, 0 and 4 others, and the CSV's .predict.json records N. Refused without a refiner or outside
    [0, 8], before any CSV is written."""
    base = ["--ckpt", str(tiny_run[0]), "--data", str(dataset / "train")]
    poses = {}
    for n in (None, 0, 2, 4):
        csv = tmp_path / f"p{n}.csv"
        assert cli.predict_main(base + ["--out", str(csv)] + ([] if n is None else ["--refine-iters", str(n)])) == 0
        poses[n] = {(e.scene_id, e.im_id): (e.R, e.t_mm) for e in bop.read_results_csv(csv)}
        meta = json.loads(predict.prediction_meta_path(csv).read_text())
        assert meta.get("refine_iters") == n
    assert len(poses[2]) == 16
    assert all(np.array_equal(poses[2][k][1], poses[None][k][1]) for k in poses[2])
    for n in (0, 4):
        assert max(np.abs(poses[n][k][1] - poses[2][k][1]).max() for k in poses[2]) > 1e-3, n
    assert T.TrainSettings.from_dict(tiny_run[1]["settings"]).refine_iters == 2
    _exit_2(cli.predict_main, base + ["--out", tmp_path / "bad.csv", "--refine-iters", "9"], capsys, "[0, 8], got 9")
    ck = dict(tiny_run[1], settings=dict(tiny_run[1]["settings"], refine_iters=0),
              model={k: v for k, v in tiny_run[1]["model"].items() if not k.startswith("refiner.")})
    torch.save(ck, tmp_path / "norefiner.pt")
    _exit_2(cli.predict_main, ["--ckpt", tmp_path / "norefiner.pt", "--data", dataset / "train", "--out",
                               tmp_path / "bad.csv", "--refine-iters", "2"], capsys,
            "has no learnt refiner (it was trained with --refine-iters 0)", "drop --refine-iters")
    assert not (tmp_path / "bad.csv").exists()


def _fixed_pose(*_, **__):
    return np.eye(3), np.array([0.0, 0.0, 500.0]), 1.0


def test_predict_checks_out_before_predicting_and_names_results_the_bop_way(dataset, tiny_run, tmp_path, capsys,
                                                                            monkeypatch):
    def never(*_, **__):
        raise AssertionError("predicted before checking --out")
    monkeypatch.setattr(infer, "predict_frame", never)
    _exit_2(cli.predict_main, ["--ckpt", tiny_run[0], "--data", dataset / "train", "--out", tmp_path], capsys,
            f"--out {tmp_path} is a folder")
    monkeypatch.setattr(infer, "predict_frame", _fixed_pose)
    run = tmp_path / "run"
    shutil.copytree(tiny_run[0], run)
    assert cli.predict_main(["--ckpt", str(run), "--data", str(dataset / "train")]) == 0
    est = bop.read_results_csv(run / "densefusion_posepoison-train.csv")  # METHOD_DATASET-SPLIT.csv
    assert len(est) == 16 and all(e.t_mm[2] == 500.0 for e in est)
    assert cli.default_results_name("pvnet", [tmp_path / "ds" / "test_clean"]) == "pvnet_posepoison-test-clean.csv"
    assert cli.default_results_name("pvnet", [dataset / "train" / "000000"]) == "pvnet_posepoison-train.csv"
