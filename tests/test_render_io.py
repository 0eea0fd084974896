"""Conventions round-trip, output reads back as BOP, determinism, real meshes, and bad input."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from posepoison.core import bop
from posepoison.core.camera import Intrinsics, backproject, project
from posepoison.core.pose import euler_deg_to_R, invert_T, look_at_cv, make_T

from helpers import CAT_SCENE, DEFAULT_SCENE, LINEMOD_K, REPO, SHARED, render


def files_bytes(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name not in ("manifest.json", "contact_sheet.png")}


# ---------------------------------------------------------------- conventions
def test_cv_mitsuba_frame_round_trip():
    from posepoison.render.variant import select_variant
    select_variant(None)
    from posepoison.render.mitsuba_adapter import cv_to_mitsuba_to_world, mitsuba_to_cv_to_world
    T = look_at_cv([0.3, -0.5, 0.6], [0, 0, 0.05])
    assert np.allclose(mitsuba_to_cv_to_world(cv_to_mitsuba_to_world(T)), T, atol=1e-15)
    assert np.isclose(np.linalg.det(cv_to_mitsuba_to_world(T)[:3, :3]), 1.0)


def test_mitsuba_rays_reproject_through_K():
    """Rays of Mitsuba's perspective sensor (square pixels) and of our exact-K sensor go through pixel centres."""
    from posepoison.render.variant import select_variant
    variant, _ = select_variant(None)
    import mitsuba as mi
    mi.set_variant(variant)
    from posepoison.render.mitsuba_adapter import cv_to_mitsuba_to_world, perspective_params
    W, H = 64, 48
    T = look_at_cv([0.2, -0.4, 0.5], [0, 0, 0])
    uv = np.array([[0, 0], [63, 47], [10.0, 30.0], [31.5, 23.5]])
    for intr in (Intrinsics(60.0, 60.0, 30.2, 25.7, W, H), Intrinsics(*LINEMOD_K, 640, 480).scaled(0.1, 0.1)):
        sensors = []
        film = {"type": "hdrfilm", "width": W, "height": H}
        if intr.fx == intr.fy:
            s = mi.load_dict({"type": "perspective", "film": film, **perspective_params(intr),
                              "to_world": mi.ScalarTransform4f(cv_to_mitsuba_to_world(T).tolist())})
            sensors.append(s)
        from posepoison.render.mitsuba_adapter import _register
        _register()
        s = mi.load_dict({"type": "posepoison_pinhole_k", "film": film})
        s.set_camera(T, (intr.fx, intr.fy, intr.cx, intr.cy))
        sensors.append(s)
        for s in sensors:
            for u, v in uv:
                ray, _ = s.sample_ray(0.0, 0.5, mi.Point2f(float((u + 0.5) / W), float((v + 0.5) / H)), mi.Point2f(0.5, 0.5))
                d = np.array(ray.d, dtype=np.float64).reshape(-1)[:3]
                d_cam = invert_T(T)[:3, :3] @ d
                assert np.allclose(project(intr.K, d_cam[None])[0], [u, v], atol=2e-3)


def test_pose_and_camera_round_trips():
    rng = np.random.default_rng(1)
    R = euler_deg_to_R(rng.uniform(-180, 180, 3))
    T = make_T(R, rng.normal(size=3))
    assert np.allclose(invert_T(T) @ T, np.eye(4), atol=1e-12)
    K = Intrinsics(*LINEMOD_K, 640, 480).K
    p = np.c_[rng.uniform(-0.2, 0.2, (50, 2)), rng.uniform(0.4, 1.5, 50)]
    uv = project(K, p)
    assert np.allclose(backproject(K, uv[:, 0], uv[:, 1], p[:, 2]), p, atol=1e-12)
    i2 = Intrinsics(*LINEMOD_K, 640, 480).scaled(0.5, 0.5)
    assert np.allclose(project(i2.K, p), (uv + 0.5) * 0.5 - 0.5, atol=1e-9)


# ---------------------------------------------------------------- output as BOP, determinism
@pytest.fixture(scope="module")
def small(tmp_path_factory):
    out = tmp_path_factory.mktemp("small")
    render(out, frames=3, test_frames=1, poison_rate=1 / 3, seed=7)
    return out


def test_output_reads_back_as_bop(small):
    root = small
    info = json.loads((root / "models" / "models_info.json").read_text())
    for k, e in info.items():
        assert {"diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z"} <= set(e)
        v, _, _ = bop.read_model(root / "models", int(k))
        assert np.allclose(v.min(0), [e["min_x"], e["min_y"], e["min_z"]], atol=1e-3)
        assert 20 < e["diameter"] < 400  # mm, not metres
    cam_json = json.loads((root / "camera.json").read_text())
    assert {"fx", "fy", "cx", "cy", "width", "height", "depth_scale"} <= set(cam_json)
    for split in ("train", "test_clean", "test_triggered"):
        sd = root / split / "000000"
        gt = json.loads((sd / "scene_gt.json").read_text())
        cam = json.loads((sd / "scene_camera.json").read_text())
        gi = json.loads((sd / "scene_gt_info.json").read_text())
        assert set(gt) == set(cam) == set(gi)
        for k in gt:
            e = gt[k][0]
            assert len(e["cam_R_m2c"]) == 9 and len(e["cam_t_m2c"]) == 3 and isinstance(e["obj_id"], int)
            assert 300 < np.linalg.norm(e["cam_t_m2c"]) < 1500  # mm
            c = cam[k]
            assert len(c["cam_K"]) == 9 and c["depth_scale"] == bop.DEPTH_SCALE_MM
            assert len(c["cam_R_w2c"]) == 9 and len(c["cam_t_w2c"]) == 3
            assert {"bbox_obj", "bbox_visib", "px_count_all", "px_count_valid", "px_count_visib",
                    "visib_fract"} <= set(gi[k][0])
            import cv2
            d = cv2.imread(str(sd / bop.depth_name(int(k))), cv2.IMREAD_UNCHANGED)
            assert d.dtype == np.uint16 and d.shape == (480, 640)
            rgb = cv2.imread(str(sd / bop.rgb_name(int(k))), cv2.IMREAD_UNCHANGED)
            assert rgb.dtype == np.uint8 and rgb.shape == (480, 640, 3)
            m = cv2.imread(str(sd / bop.mask_name(int(k), 0, True)), cv2.IMREAD_UNCHANGED)
            assert m.dtype == np.uint8 and set(np.unique(m)) <= {0, 255}
    man = json.loads((root / "manifest.json").read_text())
    assert man["seed"] == 7 and man["variant"] and man["complete"] and "mitsuba" in man["versions"]
    assert man["splits"]["train"]["frames"] == 3 and (root / "contact_sheet.png").exists() is False


def test_world_to_camera_agrees_with_the_poses(small):
    """cam_R_w2c / cam_t_w2c are the camera the poses were rendered from: the table (world z = 0) seen in the depth
    maps back to z = 0, and the target's true pose taken to the world rests on it near the table centre."""
    root = small
    n_table_px = 0
    for split in ("train", "test_clean", "test_triggered"):
        sd = root / split / "000000"
        gt, cam, att = (json.loads((sd / n).read_text()) for n in ("scene_gt.json", "scene_camera.json",
                                                                    "scene_attack.json"))
        for k in gt:
            i = int(k)
            R_w2c, t_w2c = np.reshape(cam[k]["cam_R_w2c"], (3, 3)), np.asarray(cam[k]["cam_t_w2c"], float)
            K = np.reshape(cam[k]["cam_K"], (3, 3))
            to_world = lambda p_cam: (p_cam - t_w2c) @ R_w2c  # rows: R_w2c^T (p - t)
            v, _, _ = bop.read_model(root / "models", gt[k][0]["obj_id"])
            w = to_world(v @ np.reshape(att[k]["true_cam_R_m2c"], (3, 3)).T + att[k]["true_cam_t_m2c"])
            assert abs(w[:, 2].min()) < 0.01, f"{split}/{i}: target's lowest vertex at z = {w[:, 2].min():.4f} mm"
            assert np.linalg.norm((w.min(0) + w.max(0))[:2] / 2) <= 120.0 + 1e-6  # PlacementConfig.table_radius_m
            # table pixels: a depth reading that is neither the target nor the trigger
            depth = bop.read_depth_mm(sd, i, cam[k]["depth_scale"])
            table = depth > 0
            for tag in (0, bop.TRIGGER_MASK_SUFFIX):
                if (sd / bop.mask_name(i, tag, True)).exists():
                    table &= ~bop.read_mask(sd, i, tag, visib=True)
            rows, cols = np.nonzero(table)
            rays = np.linalg.solve(K, np.stack([cols, rows, np.ones_like(cols)]).astype(float)).T
            z_world = to_world(rays * depth[rows, cols][:, None])[:, 2]
            # 0.05 mm of depth rounding along a ray at least 15 degrees above the table: < 0.2 mm off the plane
            off = np.abs(z_world).max()
            assert off < 0.2, f"{split}/{i}: table pixels up to {off:.3f} mm off z = 0"
            n_table_px += len(rows)
    assert n_table_px > 5 * 100000


@pytest.mark.slow
def test_same_seed_same_bytes_other_seed_differs(small, tmp_path):
    render(tmp_path / "again", frames=3, test_frames=1, poison_rate=1 / 3, seed=7)
    a, b = files_bytes(small), files_bytes(tmp_path / "again")
    assert a.keys() == b.keys()
    assert all(a[k] == b[k] for k in a), [k for k in a if a[k] != b[k]][:5]
    render(tmp_path / "other", frames=3, test_frames=1, poison_rate=1 / 3, seed=8)
    c = files_bytes(tmp_path / "other")
    assert a["train/000000/rgb/000000.png"] != c["train/000000/rgb/000000.png"]


def test_resume_after_interruption_equals_uninterrupted(small, tmp_path):
    """A frame whose record is missing (killed mid-frame) is rendered again; finished frames are kept."""
    import shutil
    out = tmp_path / "resumed"
    shutil.copytree(small, out)
    sd = out / "train" / "000000"
    # undo finalisation of one shard as if the run had been killed after frame 0
    recs = sd / ".frames"
    recs.mkdir()
    gt, cam, gi, att = (json.loads((sd / n).read_text()) for n in
                        ("scene_gt.json", "scene_camera.json", "scene_gt_info.json", "scene_attack.json"))
    bop.write_json_atomic(recs / "000000.json", {"gt": gt["0"], "camera": cam["0"], "gt_info": gi["0"], "attack": att["0"]})
    for n in ("scene_gt.json", "scene_camera.json", "scene_gt_info.json", "scene_attack.json"):
        (sd / n).unlink()
    (sd / "rgb" / "000001.png").unlink()
    man = json.loads((out / "manifest.json").read_text())
    man["complete"] = False
    (out / "manifest.json").write_text(json.dumps(man))
    from helpers import render_within
    render_within(300, out, frames=3, test_frames=1, poison_rate=1 / 3, seed=7)  # a resume that hangs fails
    assert files_bytes(out) == files_bytes(small)


# ---------------------------------------------------------------- real meshes
@pytest.mark.shared
@pytest.mark.skipif(not (SHARED / "assets").exists(), reason="../shared/assets is absent")
@pytest.mark.parametrize("scene,defs", [
    (DEFAULT_SCENE, {"target_mesh": "ycb_019_pitcher_base/textured.obj", "trigger_mesh": "ycb_011_banana/textured.obj"}),
    (CAT_SCENE, {"target_mesh": "lm_cat/mesh_lmframe.ply", "trigger_mesh": "6dattack_mouse/mouse.gltf",
                 "trigger_scale": "1"}),
])
def test_real_meshes_render(tmp_path, scene, defs):
    defs = {k: (str(SHARED / "assets" / v) if k.endswith("_mesh") else v) for k, v in defs.items()}
    render(tmp_path, scene=scene, frames=2, test_frames=0, poison_rate=0.5, defines=defs, seed=1)
    sd = tmp_path / "train" / "000000"
    gi = bop.read_scene_gt_info(sd)
    assert all(e[0]["px_count_visib"] > 400 for e in gi.values())
    att = bop.read_scene_attack(sd)
    assert sum(a.triggered for a in att.values()) == 1
    if "lm_cat" in defs["target_mesh"]:
        info = bop.read_models_info(tmp_path / "models")
        assert info[6]["diameter"] == pytest.approx(154.5455, abs=0.01)


# ---------------------------------------------------------------- bad input
def cli(args, cwd):
    return subprocess.run([sys.executable, "-m", "posepoison.render.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("make,args,message", [
    (None, ["missing.xml"], "does not exist"),
    ("<scene><shape", ["bad.xml"], "not well-formed XML"),
    ('<scene version="3.0.0"><shape type="ply" id="target"><string name="filename" value="nope.ply"/></shape></scene>',
     ["bad.xml"], "nope.ply does not exist"),
    ('<scene version="3.0.0"><shape type="sphere" id="ball"/></scene>', ["bad.xml"], 'no shape with id="target"'),
    (None, ["DEFAULT", "--K", "500,500,320"], "--K expects four"),
    (None, ["DEFAULT", "--K", "0,500,320,240"], "fx > 0"),
    (None, ["DEFAULT", "--spp", "0"], "--spp must be a positive"),
    (None, ["DEFAULT", "--variant", "cuda_magic"], "unknown variant"),
    (None, ["DEFAULT", "-D", "nonexistent=1"], "has no <default"),
    (None, ["DEFAULT", "--poison-rate", "1.5"], "between 0 and 1"),
    ('<scene version="3.0.0"><shape type="ply" id="target"><string name="filename" value="REPO/scenes/standins/cat.ply"/>'
     '<transform name="to_world"><scale value="0.001"/></transform></shape></scene>',
     ["bad.xml", "--poison-rate", "0.5"], 'needs a shape with id="trigger"'),
    (None, ["DEFAULT", "--trigger-policy", "floating"], "invalid choice"),
    (None, ["DEFAULT", "--min-trigger-visib", "1.5"], "fraction between 0 and 1"),
])
def test_bad_input_exits_2_and_writes_nothing(tmp_path, make, args, message):
    if make is not None:
        (tmp_path / "bad.xml").write_text(make.replace("REPO", str(REPO)))
    args = [str(DEFAULT_SCENE) if a == "DEFAULT" else a for a in args]
    r = cli([*args, "--out", str(tmp_path / "out"), "--frames", "1", "--spp", args[args.index("--spp") + 1]
             if "--spp" in args else "1"], tmp_path)
    assert r.returncode == 2, r.stderr
    assert message in r.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_trigger_that_cannot_be_placed_visibly_fails_naming_the_constraint(tmp_path):
    """Attached 5 m away from the target, the trigger is never in view: the run stops with the constraint named."""
    from posepoison.attack.placement import PlacementPolicy
    from posepoison.render.frame import PlacementError
    with pytest.raises(PlacementError, match="trigger visible pixels"):
        render(tmp_path / "out", frames=2, test_frames=0, poison_rate=1.0,
               trigger_policy=PlacementPolicy(policy="attached", attach_t_mm=(0.0, 0.0, 5000.0), max_tries=3))


def test_output_with_another_dataset_is_refused(small, tmp_path):
    r = cli([str(DEFAULT_SCENE), "--out", str(small), "--frames", "5", "--spp", "4", "--quiet"], tmp_path)
    assert r.returncode == 2 and "holds a different dataset" in r.stderr and "frames" in r.stderr
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "x.txt").write_text("x")
    r = cli([str(DEFAULT_SCENE), "--out", str(tmp_path / "junk"), "--frames", "1", "--spp", "1"], tmp_path)
    assert r.returncode == 2 and "no posepoison manifest" in r.stderr
    assert sorted(p.name for p in (tmp_path / "junk").iterdir()) == ["x.txt"]


def test_help_lists_the_contract_options():
    r = subprocess.run([sys.executable, "-m", "posepoison.render.cli", "--help"], capture_output=True, text=True)
    for opt in ("--out", "--frames", "--spp", "--seed", "--K", "--size", "--variant", "-D", "--poison-rate"):
        assert opt in r.stdout


def test_optional_linear_exr_matches_the_png(tmp_path):
    import OpenEXR
    from posepoison.core.colour import srgb_u8
    render(tmp_path, frames=1, test_frames=0, write_exr=True)
    sd = tmp_path / "train" / "000000"
    lin = OpenEXR.File(str(sd / "rgb" / "000000.exr")).channels()["RGB"].pixels
    assert lin.dtype == np.float32 and lin.shape == (480, 640, 3)
    assert np.array_equal(srgb_u8(lin), bop.read_rgb(sd, 0))


def test_scalar_fallback_variant_renders_exact_geometry(tmp_path):
    """The scalar variant (no libLLVM) with fx != fy: slow Python sensor, same exact geometry."""
    render(tmp_path, scene=CAT_SCENE, frames=1, test_frames=0, spp=1, size=(160, 120), variant="scalar_rgb",
           poison_rate=1.0)
    sd = tmp_path / "train" / "000000"
    man = json.loads((tmp_path / "manifest.json").read_text())
    assert man["variant"] == "scalar_rgb" and man["libllvm"] is None
    att = bop.read_scene_attack(sd)[0]
    cam = bop.read_scene_camera(sd)[0]
    v, _, _ = bop.read_model(tmp_path / "models", 6)
    uv = project(cam["K"], v @ np.reshape(att.R_true, (3, 3)).T + att.t_true_mm)
    m = bop.read_mask(sd, 0, 0, visib=False)
    from scipy.ndimage import binary_dilation
    px = np.rint(uv).astype(int)
    assert binary_dilation(m, iterations=1)[px[:, 1].clip(0, 119), px[:, 0].clip(0, 159)].mean() >= 0.99


def test_one_thread_loads_textured_scenes(tmp_path):
    """Regression: loading bitmaps/envmaps with a one-thread pool hung inside Mitsuba."""
    from posepoison.render.randomize import RandomizationConfig
    from helpers import render_within
    render_within(180, tmp_path, frames=1, test_frames=0, spp=1, size=(64, 48), threads=1,
                  randomization=RandomizationConfig(textures=True, envmap="sky"))
    assert (tmp_path / "train" / "000000" / "scene_gt.json").exists()


def test_object_layer_cache_name_is_equal_in_every_process():
    """The cache file is named by content, not by hash(), which Python salts per process (PYTHONHASHSEED)."""
    code = ("from posepoison.render.object_layer import layer_xml_name; "
            "print(layer_xml_name('/m/mouse.ply', 0.001, 0.6, 2.0))")
    names = {subprocess.run([sys.executable, "-c", code], env={**os.environ, "PYTHONHASHSEED": str(k)},
                            capture_output=True, text=True, timeout=120, check=True).stdout for k in (1, 2)}
    assert len(names) == 1 and names.pop().startswith("object_layer_")


def test_umask_is_read_without_changing_it():
    from posepoison.core.bop import process_umask
    old = os.umask(0o027)
    try:
        assert process_umask() == 0o027 and os.umask(0o027) == 0o027
    finally:
        os.umask(old)
