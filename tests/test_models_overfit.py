"""The three pose networks can fit 16 frames of a tiny synthetic BOP dataset (apart from tests/test_models_train.py
so that the test runner can run these long trainings beside the other files)."""
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

sys.path.insert(0, str(Path(__file__).parent))
import synthetic_bop  # noqa: E402
from model_helpers import add_over_diameter as _add_over_diameter, batch as _batch, settings as _settings  # noqa: E402,E501

from posepoison.models import data, densefusion, keypoints, posediffusion, pvnet, train as T  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return synthetic_bop.build_dataset(tmp_path_factory.mktemp("syn") / "ds", n_frames=16, seed=0)


@pytest.mark.slow
def test_densefusion_overfits_16_samples(dataset, tmp_path):
    s = _settings(dataset, tmp_path, "densefusion", augment=False)
    b, _, _ = _batch(s, dataset)
    torch.manual_seed(0)
    net = densefusion.DenseFusion(emb=16, width=32, refine_iters=2)
    opt = torch.optim.Adam(net.parameters(), 2e-3)
    steps = 120  # mean ADD 0.013 d at 100 steps, 0.005 d at 200: the 0.1 d bound holds with a wide margin
    for i in range(steps):
        for g in opt.param_groups:
            g["lr"] = 2e-3 * (0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * i / steps)))
        loss, logs = T.batch_loss("densefusion", net, b, "fp32")  # estimator + refiner losses
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    with torch.no_grad():
        R, t_mm, _ = densefusion.best_pose(*net(b["rgb"], b["points_mm"], b["choose"]), b["keypoints_mm"][:, -1])
        R_r, t_r, _ = densefusion.estimate(net, b["rgb"], b["points_mm"], b["choose"], b["keypoints_mm"][:, -1])
    err, err_r = _add_over_diameter(R, t_mm, b), _add_over_diameter(R_r, t_r, b)
    assert err.mean() < 0.1, err  # the ADD-0.1d criterion, on average over the 16 training frames
    assert err_r.mean() < 0.1, err_r  # and after the learnt refiner


@pytest.mark.slow
def test_pvnet_overfits_16_samples(dataset, tmp_path):
    s = _settings(dataset, tmp_path, "pvnet", augment=False, full_frame_prob=0.0, width=16)
    b, _, geom = _batch(s, dataset)
    net = T.build_model(s)
    opt = torch.optim.Adam(net.parameters(), 3e-3)
    steps = 450
    for i in range(steps):
        for g in opt.param_groups:
            g["lr"] = 3e-3 * (0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * i / steps)))
        loss, _ = T.batch_loss("pvnet", net, b)
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    with torch.no_grad():
        seg, vec = net(b["rgb"])
    errs = []
    for i in range(16):
        kp, _ = pvnet.vote_keypoints(seg[i], vec[i], generator=torch.Generator().manual_seed(i))
        errs.append(np.linalg.norm(kp.numpy() - b["kp2d"][i].numpy(), axis=1).mean())
    # px in the 64 x 64 test crop (a 128 px crop and more steps do better; the test must stay short)
    assert np.mean(errs) < 5.0, errs
    assert np.max(errs) < 10.0, errs


def test_posediffusion_overfits_16_samples(dataset, tmp_path):
    s = _settings(dataset, tmp_path, "posediffusion", augment=False)
    refs = data.index_frames(s.data)[:16]
    geom = keypoints.object_geometry(dataset / "models", refs[0].obj_id, s.n_model_points)
    ds = T.make_dataset(s, refs, geom, train=True)
    net = T.build_model(s)
    opt = torch.optim.Adam(net.parameters(), 2e-3)
    steps = 150  # mean 0.014 d, max 0.043 d at 150 steps
    for i in range(steps):  # fresh diffusion draws every step: the (epoch, index) keys of the dataset
        for g in opt.param_groups:
            g["lr"] = 2e-3 * (0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * i / steps)))
        b = next(iter(DataLoader([ds[(i, j)] for j in range(16)], batch_size=16)))
        loss, _ = T.batch_loss("posediffusion", net, b)
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    R, t_mm, _ = posediffusion.predict(net, b["rgb"], b["K"], b["keypoints_mm"][0, -1], b["diameter_mm"],
                                       generator=torch.Generator().manual_seed(0))
    err = _add_over_diameter(R, t_mm, b)
    assert err.mean() < 0.05 and err.max() < 0.1, err  # sampled poses (10 DDIM steps, 8 chains) on the training frames
