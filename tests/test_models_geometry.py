"""Geometry of the pose models: quaternion conversions, RANSAC voting, PnP, crop intrinsics, keypoints."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from posepoison.models import data, keypoints, posediffusion, quaternion, ransac, refine, rot6d
from posepoison.core.camera import project
from posepoison.core.pose import rotation_angle_deg

torch.set_num_threads(1)
K_LM = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])


def test_quaternion_roundtrip_both_signs():
    R = torch.from_numpy(Rotation.random(500, random_state=1).as_matrix())
    q = quaternion.R_to_quat(R)
    assert torch.all(q[:, 0] >= 0)
    assert torch.allclose(q.norm(dim=1), torch.ones(500, dtype=q.dtype), atol=1e-12)
    assert torch.allclose(quaternion.quat_to_R(q), R, atol=1e-12)
    assert torch.allclose(quaternion.quat_to_R(-q), R, atol=1e-12)
    # a random quaternion of either sign comes back as the w >= 0 representative
    qr = quaternion.quat_normalize(torch.randn(500, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(0)))
    back = quaternion.R_to_quat(quaternion.quat_to_R(qr))
    assert torch.allclose(back, torch.where(qr[:, :1] < 0, -qr, qr), atol=1e-10)


def test_quaternion_order_is_wxyz():
    # 90 degrees about z: q = (cos 45, 0, 0, sin 45); scipy's as_quat is (x, y, z, w)
    q = torch.tensor([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)], dtype=torch.float64)
    R = quaternion.quat_to_R(q).numpy()
    assert np.allclose(R, Rotation.from_euler("z", 90, degrees=True).as_matrix(), atol=1e-12)
    Rs = Rotation.random(20, random_state=3)
    ours = quaternion.R_to_quat(torch.from_numpy(Rs.as_matrix())).numpy()
    xyzw = Rs.as_quat()
    ref = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    ref *= np.sign(ref[:, :1])
    assert np.allclose(ours, ref, atol=1e-10)


def test_quaternion_near_180_degrees():
    R = torch.from_numpy(Rotation.from_rotvec(np.array([[np.pi - 1e-7, 0, 0], [0, np.pi, 0], [1, 1, 1]]) *
                                               np.array([[1], [1], [np.pi / np.sqrt(3)]])).as_matrix())
    assert torch.allclose(quaternion.quat_to_R(quaternion.R_to_quat(R)), R, atol=1e-10)


def test_sixd_roundtrip_and_gram_schmidt():
    R = torch.from_numpy(Rotation.random(200, random_state=2).as_matrix())
    x = rot6d.R_to_sixd(R)
    assert x.shape == (200, 6) and torch.allclose(x[:, :3], R[:, :, 0]) and torch.allclose(x[:, 3:], R[:, :, 1])
    assert torch.allclose(rot6d.sixd_to_R(x), R, atol=1e-12)
    # any 6-vector gives a proper rotation; scaling and a component of b along a do not change it
    y = torch.randn(200, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    Ry = rot6d.sixd_to_R(y)
    assert torch.allclose(Ry.transpose(1, 2) @ Ry, torch.eye(3, dtype=torch.float64).expand(200, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(Ry), torch.ones(200, dtype=torch.float64), atol=1e-12)
    y2 = torch.cat([3.0 * y[:, :3], 0.5 * y[:, 3:] + 2.0 * y[:, :3]], dim=1)
    assert torch.allclose(rot6d.sixd_to_R(y2), Ry, atol=1e-10)


def test_posediffusion_pose_code_roundtrip():
    rng = np.random.default_rng(4)
    R = torch.from_numpy(Rotation.random(50, random_state=4).as_matrix()).float()
    t = torch.from_numpy(np.c_[rng.uniform(-200, 200, (50, 2)), rng.uniform(400, 1500, 50)]).float()
    K = torch.tensor([[[700.0, 0, 60.0], [0, 650.0, 70.0], [0, 0, 1]]]).expand(50, 3, 3)  # fx != fy, crop offset
    c = torch.tensor([5.0, -10.0, 120.0])  # bbox centre away from the origin
    code = posediffusion.encode_pose(R, t, c, K, 128, torch.full((50,), 250.0))
    R2, t2 = posediffusion.decode_pose(code, c, K, 128, torch.full((50,), 250.0))
    assert torch.allclose(R2, R, atol=1e-5) and torch.allclose(t2, t, atol=0.05)
    # the (du, dv) part is the crop-pixel projection of the centre relative to the crop middle
    tc = (R @ c[:, None])[:, :, 0] + t
    uv = project(K[0].double().numpy(), tc.double().numpy())
    assert np.allclose(code[:, 6:8].numpy() / posediffusion.TRANS_SCALE, uv / 128 - 0.5, atol=1e-5)


def test_icp_refines_a_perturbed_pose_from_a_partial_view():
    rng = np.random.default_rng(5)
    # an asymmetric object: a 200 x 120 x 80 mm box with a 60 mm post on one corner, densely sampled
    box_v = np.array([[x, y, z] for x in (-100, 100) for y in (-60, 60) for z in (0, 80)], float)
    import trimesh
    mesh = trimesh.util.concatenate([trimesh.convex.convex_hull(box_v),
                                     trimesh.creation.box((30, 30, 60), trimesh.transformations.translation_matrix((80, 40, 110)))])
    model = keypoints.sample_surface_points(mesh.vertices, mesh.faces, 6000, rng)
    R = Rotation.from_euler("xyz", [120, 20, 40], degrees=True).as_matrix()
    t = np.array([30.0, -20.0, 800.0])
    cam = model @ R.T + t
    vis = cam[:, 2] < np.median(cam[:, 2])            # the near half: a partial view, as a depth camera sees it
    obs = cam[vis][rng.choice(vis.sum(), 1500, replace=False)] + rng.normal(0, 0.5, (1500, 3))
    outl = rng.uniform(-150, 150, (100, 3)) + t        # 6 % stray points (mask edges)
    R0 = Rotation.from_rotvec(np.radians(6) * np.array([0.6, 0.0, 0.8])).as_matrix() @ R
    t0 = t + np.array([12.0, -8.0, 10.0])
    R1, t1 = refine.icp_refine(R0, t0, np.concatenate([obs, outl]), model[::2], iters=50)
    assert rotation_angle_deg(R1, R) < 0.5 and np.linalg.norm(t1 - t) < 1.5, (rotation_angle_deg(R1, R), t1 - t)
    assert rotation_angle_deg(R0, R) > 5.9                                # it started 6 degrees and 18 mm off
    A = rng.normal(size=(50, 3))
    Rk, tk = refine.kabsch(A, A @ R.T + t)
    assert np.allclose(Rk, R, atol=1e-10) and np.allclose(tk, t, atol=1e-8)


def _noisy_directions(kp, coords, outlier_frac, sigma_deg, rng):
    """(N,2) unit directions from coords to kp with Gaussian angular noise and a fraction of uniform outliers."""
    d = kp[None] - coords
    ang = np.arctan2(d[:, 1], d[:, 0]) + np.radians(sigma_deg) * rng.normal(size=len(coords))
    out = rng.random(len(coords)) < outlier_frac
    ang[out] = rng.uniform(-np.pi, np.pi, size=out.sum())
    return np.stack([np.cos(ang), np.sin(ang)], axis=1)


def test_ransac_recovers_keypoint_with_noise_and_outliers():
    rng = np.random.default_rng(0)
    kps = np.array([[64.3, 50.7], [10.2, 100.9], [140.0, -20.5]])  # the last one lies outside the image
    coords = rng.uniform(0, 128, size=(3000, 2))
    dirs = np.stack([_noisy_directions(kp, coords, 0.3, 1.0, rng) for kp in kps])
    est, inl = ransac.ransac_vote(torch.from_numpy(coords), torch.from_numpy(dirs), n_hyp=128,
                                  generator=torch.Generator().manual_seed(0))
    err = np.linalg.norm(est.numpy() - kps, axis=1)
    assert np.all(err < 1.0), err
    assert np.all(inl.numpy() > 0.5)


def test_pnp_recovers_pose():
    rng = np.random.default_rng(2)
    kp3d = rng.uniform(-50, 50, size=(9, 3))
    for _ in range(5):
        R = Rotation.random(random_state=rng.integers(1 << 30)).as_matrix()
        t = np.array([rng.uniform(-60, 60), rng.uniform(-40, 40), rng.uniform(400, 900)])
        uv = project(K_LM, kp3d @ R.T + t)
        R_est, t_est = ransac.solve_pnp(kp3d, uv, K_LM)
        assert rotation_angle_deg(R_est, R) < 0.1
        assert np.linalg.norm(t_est - t) < 1.0


def test_crop_K_matches_warp():
    # a point projected with the crop K lands where the warped image puts the original pixel
    box = np.array([201.3, 150.7, 173.0])
    size = 128
    Kc = data.crop_K(K_LM, box, size)
    P = np.array([[10.0, -20.0, 500.0], [-40.0, 30.0, 700.0]])
    uv = project(K_LM, P)
    A = data.crop_affine(box, size)
    assert np.allclose(project(Kc, P), uv @ A[:, :2].T + A[:, 2], atol=1e-9)
    img = np.zeros((480, 640), np.uint8)
    img[300, 260] = 255
    c = data.crop_image(img, box, size, nearest=True)
    v, u = np.argwhere(c == 255)[0]
    assert np.allclose(np.array([260, 300]) @ A[:, :2].T + A[:, 2], [u, v], atol=0.5)


def test_fps_keypoints_spread():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, size=(2000, 3))
    kp = keypoints.farthest_point_sampling(pts, 8, np.zeros(3))
    d = np.linalg.norm(kp[:, None] - kp[None], axis=-1) + np.eye(8) * 10
    assert d.min() > 0.8  # well spread, no duplicates
    field = keypoints.vector_field(np.array([[3.0, 4.0]]), 8, 8)
    assert field.shape == (2, 8, 8)
    assert np.allclose(field[:, 0, 0], [0.6, 0.8])


def test_densefusion_centre_parametrisation_recovers_origin_pose():
    # the network predicts the translation of the bbox centre c; loss and best_pose must agree with the origin's pose
    from posepoison.models import densefusion
    rng = np.random.default_rng(3)
    R = Rotation.random(random_state=4).as_matrix()
    t = np.array([30.0, -20.0, 700.0])
    c = np.array([-26.0, 0.0, 120.0])                      # off-centre origin, like the pitcher stand-in's
    mp = rng.normal(size=(50, 3)) * 60 + c
    q = quaternion.R_to_quat(torch.tensor(R))[None, None].repeat(1, 4, 1).float()
    t_c = torch.tensor((R @ c + t) * 1e-3)[None, None].repeat(1, 4, 1).float()
    dis = densefusion.per_point_add_m(q, t_c, torch.tensor(mp)[None], torch.tensor(R)[None], torch.tensor(t)[None],
                                      torch.tensor([False]), torch.tensor(c)[None])
    assert float(dis.max()) < 1e-6
    R_est, t_est, _ = densefusion.best_pose(q, t_c, torch.rand(1, 4), torch.tensor(c, dtype=torch.float32))
    assert np.allclose(R_est[0].numpy(), R, atol=1e-5) and np.allclose(t_est[0].numpy(), t, atol=1e-2)


def test_quat_mul_composes_rotations():
    g = torch.Generator().manual_seed(3)
    a = quaternion.quat_normalize(torch.randn(200, 4, dtype=torch.float64, generator=g))
    b = quaternion.quat_normalize(torch.randn(200, 4, dtype=torch.float64, generator=g))
    ab = quaternion.quat_mul(a, b)
    assert torch.allclose(ab.norm(dim=-1), torch.ones(200, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(quaternion.quat_to_R(ab), quaternion.quat_to_R(a) @ quaternion.quat_to_R(b), atol=1e-12)
    identity = torch.tensor([1.0, 0, 0, 0], dtype=torch.float64).expand(200, 4)
    assert torch.allclose(quaternion.quat_mul(a, identity), a) and torch.allclose(quaternion.quat_mul(identity, a), a)


def test_vote_agreement_matches_the_cosine_definition():
    """The float32 dot/distance form of RANSAC's inlier test decides as cos(angle(h - p, d)) > c in float64."""
    g = torch.Generator().manual_seed(0)
    coords = torch.rand(300, 2, dtype=torch.float64, generator=g) * 128 + 40
    dirs = torch.nn.functional.normalize(torch.randn(3, 300, 2, dtype=torch.float64, generator=g), dim=-1)
    hyp = torch.rand(3, 50, 2, dtype=torch.float64, generator=g) * 300 - 50
    to_h = hyp[:, :, None, :] - coords[None, None]
    cos = (to_h * dirs[:, None]).sum(-1) / to_h.norm(dim=-1)
    for c in (0.9, 0.99):
        # pixels whose direction points straight at the hypothesis (cos within 1e-5 of c) may go either way
        clear = (cos - c).abs() > 1e-5
        got = ransac.agreeing(hyp, coords, dirs, c)
        assert torch.equal(got[clear], (cos > c)[clear]) and got.any() and (~got).any()


def _zbuffer_depth(points_cam_mm, K, h=480, w=640):
    """(h,w) depth in mm of camera-frame points splatted to their pixel, nearest point wins (0: no reading)."""
    u, v = np.round(project(K, points_cam_mm)).astype(int).T
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    depth = np.full((h, w), np.inf)
    np.minimum.at(depth, (v[ok], u[ok]), points_cam_mm[ok, 2])
    depth[np.isinf(depth)] = 0.0
    return depth


def test_icp_multistart_undoes_a_front_for_back_yaw_that_icp_alone_keeps():
    """An object standing on its base (model z up), seen from the side, its estimate turned 180 degrees about z:
    ICP from the estimate stays turned; started also from the estimate's turns it finds the true pose, because the
    turned pose would put model surface in front of what the depth camera saw. turns=1 is plain ICP exactly."""
    import trimesh
    from posepoison.core.camera import depth_to_points
    rng = np.random.default_rng(3)
    # a 160 x 60 x 100 mm block with a 60 mm nose on its +x face, z up from the base
    mesh = trimesh.util.concatenate([trimesh.creation.box((160, 60, 100), trimesh.transformations.translation_matrix((0, 0, 50))),
                                     trimesh.creation.box((60, 40, 40), trimesh.transformations.translation_matrix((110, 0, 70)))])
    model = keypoints.sample_surface_points(mesh.vertices, mesh.faces, 20000, rng)
    # camera 700 mm away looking along the model's -y side at 20 degrees elevation, the nose to the camera's right
    R = Rotation.from_euler("xyz", [-110, 0, 10], degrees=True).as_matrix()
    t = np.array([0.0, 20.0, 700.0])
    depth = _zbuffer_depth(model @ R.T + t, K_LM)
    pts, _ = depth_to_points(K_LM, depth, depth > 0)
    tree = refine.surface_tree(model[::4])
    c = tree.data.mean(0)
    H = refine.turns_about_axis(2)[1]                               # 180 degrees about model z
    R0 = R @ H
    t0 = t + R @ c - R0 @ c + np.array([4.0, -3.0, 6.0])
    R1, t1 = refine.icp_refine(R0, t0, pts, tree)
    assert rotation_angle_deg(R1, R) > 150                         # ICP alone keeps the wrong basin
    R4, t4 = refine.icp_multistart(R0, t0, pts, tree, K_LM, depth, 186.0, turns=4)
    assert rotation_angle_deg(R4, R) < 2.0 and np.linalg.norm(t4 - t) < 3.0, (rotation_angle_deg(R4, R), t4 - t)
    Rs, ts = refine.icp_multistart(R0, t0, pts, tree, K_LM, depth, 186.0, turns=1)
    assert np.array_equal(Rs, R1) and np.array_equal(ts, t1)
    # the score prefers the truth to the turned pose; the turns are rotations about the axis
    s_true = refine.depth_fit_score(R, t, pts, tree, K_LM, depth, 4.0, 9.0)
    s_turned = refine.depth_fit_score(R1, t1, pts, tree, K_LM, depth, 4.0, 9.0)
    assert s_true > 0.9 and s_turned < s_true - 0.2, (s_true, s_turned)
    for k, T in enumerate(refine.turns_about_axis(8, (0, 0, 2))):
        assert np.allclose(T @ T.T, np.eye(3), atol=1e-12) and np.allclose(T @ [0, 0, 1], [0, 0, 1], atol=1e-12)
        assert abs(rotation_angle_deg(T, np.eye(3)) - min(45 * k, 360 - 45 * k)) < 1e-9


def test_icp_refine_many_matches_icp_refine_start_by_start():
    """The batched ICP gives each start the pose icp_refine gives it alone (to rounding), when all run the same
    iterations; kabsch is kabsch_many of one problem."""
    rng = np.random.default_rng(5)
    model = _block_with_nose(rng, 8000)
    R = Rotation.from_euler("xyz", [-100, 5, 30], degrees=True).as_matrix()
    t = np.array([10.0, -20.0, 650.0])
    obs = model[model[:, 1] < 0] @ R.T + t                         # the half of the block facing the camera
    tree = refine.surface_tree(model[::3])
    starts = [Rotation.from_rotvec(rng.normal(size=3) * 0.25).as_matrix() @ R for _ in range(3)]
    t0s = np.array([t + rng.normal(size=3) * 8 for _ in range(3)])
    Rs, ts = refine.icp_refine_many(np.stack(starts), t0s, obs, tree, iters=12, tol_mm=-1.0)
    for k in range(3):
        Rk, tk = refine.icp_refine(starts[k], t0s[k], obs, tree, iters=12, tol_mm=-1.0)
        assert np.allclose(Rs[k], Rk, atol=1e-9) and np.allclose(ts[k], tk, atol=1e-6)


def test_cube_rotations_are_the_24_turns_of_a_cube_identity_first():
    G = refine.cube_rotations()
    assert G.shape == (24, 3, 3) and np.array_equal(G[0], np.eye(3))
    assert np.allclose(G @ G.transpose(0, 2, 1), np.eye(3), atol=1e-12) and np.allclose(np.linalg.det(G), 1.0)
    assert np.allclose(np.round(G), G, atol=1e-12)                 # each maps axes onto axes
    assert len({tuple(np.round(g).astype(int).ravel()) for g in G}) == 24
    worst = max(min(rotation_angle_deg(Rotation.random(random_state=i).as_matrix(), g) for g in G) for i in range(300))
    assert 45.0 < worst <= 62.9                                    # every rotation lies within 62.8 deg of one


def test_icp_cube_search_undoes_a_tipped_estimate_that_turns_about_z_keep():
    """The block standing on its base, its estimate tipped 90 degrees about model x (onto its side) and 20 degrees
    more about z: turns about z cannot undo a tip, the 24 cube starts can, and the depth picks the right one."""
    from posepoison.core.camera import depth_to_points
    rng = np.random.default_rng(6)
    model = _block_with_nose(rng)
    R = Rotation.from_euler("xyz", [-110, 0, 10], degrees=True).as_matrix()
    t = np.array([0.0, 20.0, 700.0])
    depth = _zbuffer_depth(model @ R.T + t, K_LM)
    pts, _ = depth_to_points(K_LM, depth, depth > 0)
    pts = pts[rng.choice(len(pts), 2000, replace=False)]
    tree = refine.surface_tree(model[::4])
    c = tree.data.mean(0)
    R0 = R @ Rotation.from_euler("xz", [90, 20], degrees=True).as_matrix()
    t0 = t + R @ c - R0 @ c + np.array([5.0, 4.0, -6.0])
    R4, _ = refine.icp_multistart(R0, t0, pts, tree, K_LM, depth, 186.0, turns=4)
    assert rotation_angle_deg(R4, R) > 30                           # no turn about z undoes the tip
    Rc, tc = refine.icp_multistart(R0, t0, pts, tree, K_LM, depth, 186.0, cube=True)
    assert rotation_angle_deg(Rc, R) < 2.0 and np.linalg.norm(tc - t) < 3.0, (rotation_angle_deg(Rc, R), tc - t)


def _block_with_nose(rng, n=20000):
    import trimesh
    mesh = trimesh.util.concatenate([trimesh.creation.box((160, 60, 100), trimesh.transformations.translation_matrix((0, 0, 50))),
                                     trimesh.creation.box((60, 40, 40), trimesh.transformations.translation_matrix((110, 0, 70)))])
    return keypoints.sample_surface_points(mesh.vertices, mesh.faces, n, rng)


def test_view_fit_score_needs_no_mask_and_prefers_the_pose_that_explains_the_depth():
    """refine.view_fit_score: near 1 at the true pose; lower with the model on another object of the same depth
    image, or standing in front of what the camera saw; an occluder before the object lowers it without making it
    negative."""
    rng = np.random.default_rng(4)
    model = _block_with_nose(rng)
    tree = refine.surface_tree(model[::4])
    R = Rotation.from_euler("xyz", [-110, 0, 10], degrees=True).as_matrix()
    t = np.array([-150.0, 20.0, 800.0])
    other = np.array([[x, y, 0.0] for x in np.linspace(-60, 60, 60) for y in np.linspace(-60, 60, 60)])  # a plate
    other_cam = other @ Rotation.from_euler("x", -70, degrees=True).as_matrix().T + [200.0, 0.0, 800.0]
    depth = _zbuffer_depth(np.concatenate([model @ R.T + t, other_cam]), K_LM)
    score = lambda R_, t_, d=depth: refine.view_fit_score(R_, t_, tree, K_LM, d, 4.0, 9.0)
    s_true = score(R, t)
    s_other = score(R, np.array([200.0, 20.0, 800.0]))          # the model put where the plate is
    s_front = score(R, t - [0.0, 0.0, 60.0])                     # 60 mm nearer the camera than the object
    assert s_true > 0.8 and s_other < s_true - 0.4 and s_front < 0.0, (s_true, s_other, s_front)
    occluded = depth.copy()
    occluded[:, :240][occluded[:, :240] > 0] -= 200.0             # something 200 mm before the left of the frame
    s_occ = score(R, t, occluded)
    assert 0.0 <= s_occ < s_true, s_occ
    assert score(R, t + [0.0, 0.0, -2000.0]) == -1.0              # behind the camera: nothing to compare


def test_candidate_masks_are_told_apart_by_the_depth_their_pose_explains(monkeypatch):
    """infer.predict_frame_candidates keeps the candidate whose pose best explains the depth, in either order."""
    from posepoison.models import infer
    rng = np.random.default_rng(6)
    model = _block_with_nose(rng)
    tree = refine.surface_tree(model[::4])
    R = Rotation.from_euler("xyz", [-110, 0, 10], degrees=True).as_matrix()
    t = np.array([0.0, 20.0, 700.0])
    depth = _zbuffer_depth(model @ R.T + t, K_LM).astype(np.float32)
    right, wrong = np.zeros((480, 640), bool), np.zeros((480, 640), bool)
    right[depth > 0] = True
    wrong[10:40, 10:40] = True
    poses = {right.tobytes(): (R, t, 0.1), wrong.tobytes(): (R, t + [250.0, 0.0, 0.0], 0.9)}
    monkeypatch.setattr(infer, "predict_frame", lambda kind, m, ref, frame, *a, **k: poses[frame.mask.tobytes()])
    ref = data.FrameRef(None, 1, 0, 1, R, t, K_LM, 1.0)
    frame = data.Frame(np.zeros((480, 640, 3), np.uint8), depth, None)
    geom = keypoints.ObjectGeometry(1, np.zeros((9, 3)), model[:100], 186.0, False)
    for masks, want in (([wrong, right], 1), ([right, wrong], 0)):
        R1, t1, conf, i = infer.predict_frame_candidates("densefusion", None, ref, frame, masks, geom, 64, 100, 0, tree)
        assert i == want and np.array_equal(t1, t) and conf == 0.1
    assert infer.predict_frame_candidates("densefusion", None, ref, frame, [], geom, 64, 100, 0, tree) is None


def _block_beside_a_plate(rng):
    """(model (N,3) mm, tree, R, t, depth (480,640) mm, model_px (480,640) bool): the block with a nose posed 700 mm
    away, and a 100 x 100 mm plate facing the camera just right of it at the same depth (a neighbour a learnt mask
    spills onto)."""
    model = _block_with_nose(rng)
    tree = refine.surface_tree(model[::4])
    R = Rotation.from_euler("xyz", [-110, 0, 10], degrees=True).as_matrix()
    t = np.array([0.0, 20.0, 700.0])
    plate = np.array([[x, y, 0.0] for x in np.linspace(-50, 50, 80) for y in np.linspace(-50, 50, 80)])
    model_cam = model @ R.T + t
    return model, tree, R, t, _zbuffer_depth(np.concatenate([model_cam, plate + [170.0, 20.0, 700.0]]), K_LM), \
        _zbuffer_depth(model_cam, K_LM) > 0


def test_posed_model_mask_takes_the_objects_pixels_and_not_its_neighbours():
    """refine.posed_model_mask of a plate facing the camera at its true pose: its own pixels (IoU > 0.95 with where
    it was seen), none of a second plate 10 mm beside it at the same depth; 60 mm nearer the camera, nothing."""
    from posepoison.models.segmentation import mask_iou
    rng = np.random.default_rng(8)
    grid = np.array([[x, y, 0.0] for x in np.linspace(-50, 50, 200) for y in np.linspace(-50, 50, 200)])
    tree = refine.surface_tree(np.c_[rng.uniform(-50, 50, (5000, 2)), np.zeros(5000)])
    R, t = Rotation.from_euler("x", 20, degrees=True).as_matrix(), np.array([-60.0, 0.0, 700.0])
    own = grid @ R.T + t
    depth = _zbuffer_depth(np.concatenate([own, grid @ R.T + t + [110.0, 0.0, 0.0]]), K_LM)
    own_px = _zbuffer_depth(own, K_LM) > 0
    m = refine.posed_model_mask(R, t, tree, K_LM, depth, 15.0)
    assert mask_iou(m, own_px) > 0.95, mask_iou(m, own_px)
    assert not (m & (depth > 0) & ~own_px).any()
    assert not refine.posed_model_mask(R, t - [0.0, 0.0, 60.0], tree, K_LM, depth, 15.0).any()


def test_icp_reselect_recovers_from_a_mask_spilling_onto_a_neighbour(monkeypatch):
    """predict_frame with --refine icp, the network's pose a little off (6 degrees, 15 mm), the mask the whole
    object and a 20-px strip of the plate beside it (13 % of the mask): ICP on the mask's points is pulled off by
    the strip; two reselection rounds on the points the pose explains land near the truth. icp_reselect 0 is the
    plain path exactly."""
    from posepoison.models import infer
    model, tree, R, t, depth, model_px = _block_beside_a_plate(np.random.default_rng(9))
    plate_px = (depth > 0) & ~model_px
    x0 = np.nonzero(plate_px.any(0))[0].min()
    mask = model_px | (plate_px & (np.arange(640)[None, :] < x0 + 20))
    R0 = Rotation.from_euler("z", 6, degrees=True).as_matrix() @ R
    monkeypatch.setattr(infer, "_predict_network", lambda *a, **k: (R0, t + [12.0, -5.0, 8.0], 0.5))
    ref = data.FrameRef(None, 1, 0, 1, R, t, K_LM, 1.0)
    frame = data.Frame(np.zeros((480, 640, 3), np.uint8), depth.astype(np.float32), mask)
    geom = keypoints.ObjectGeometry(1, np.zeros((9, 3)), model[:100], 186.0, False)
    err = lambda res: (rotation_angle_deg(res[0], R), float(np.linalg.norm(res[1] - t)))
    plain = infer.predict_frame("densefusion", None, ref, frame, geom, 64, 100, 0, tree)
    again = infer.predict_frame("densefusion", None, ref, frame, geom, 64, 100, 0, tree, icp_reselect=0)
    assert np.array_equal(plain[0], again[0]) and np.array_equal(plain[1], again[1])
    resel = infer.predict_frame("densefusion", None, ref, frame, geom, 64, 100, 0, tree, icp_reselect=2)
    assert err(plain)[0] > 5.0 and err(resel)[0] < 2.5 and err(resel)[1] < 1.5, (err(plain), err(resel))
