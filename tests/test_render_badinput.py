"""render-poison on bad input: exit 2 with `render-poison: error: <problem>; <fix>`, no traceback, nothing written;
and the formats that are converted on load (STL, glTF) give the same geometry as the PLY they came from."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import trimesh

from helpers import CAT_SCENE, REPO

STANDINS = REPO / "scenes" / "standins"
# 64x48 with a focal length at which the stand-in cat covers about 430 pixels (the target needs 400)
SMALL = ["--size", "64x48", "--K=200,200,31.5,23.5", "--spp", "1", "--frames", "1", "--quiet", "--no-contact-sheet"]


def render_poison(capsys, *args) -> tuple[int, str]:
    """Run the command in this process (an uncaught exception, i.e. a traceback, fails the test); (rc, stderr)."""
    from posepoison.render.cli import main
    rc = main([str(a) for a in args])
    return rc, capsys.readouterr().err


def assert_refused(capsys, out: Path, *args, says=()):
    rc, err = render_poison(capsys, *args, "--out", out)
    assert rc == 2, err
    assert err.startswith("render-poison: error: ") and "; " in err, err
    for s in says:
        assert s in err, err
    assert not out.exists(), "a refused run wrote into --out"
    return err


# ---------------------------------------------------------------- 1. the scene argument is a directory
def test_scene_that_is_a_directory_is_refused_naming_a_scene_inside(capsys, tmp_path):
    err = assert_refused(capsys, tmp_path / "out", REPO / "scenes", *SMALL, says=["is a directory"])
    named = err.strip().rsplit("e.g. ", 1)[1]  # the fix names a scene file in that folder
    assert named.endswith(".xml") and (REPO / "scenes" / Path(named).name).is_file()


# ---------------------------------------------------------------- 2. damaged meshes
def _ascii_ply(path: Path) -> bytes:
    trimesh.load(STANDINS / "mouse.ply", process=False).export(path, encoding="ascii")
    return path.read_bytes()


@pytest.mark.parametrize("damage,says", [
    ("header_cut", "header is cut off"),          # was a traceback (IndexError: list index out of range)
    ("binary_cut", "could not be read as PLY"),   # was "PLY is unexpected length!" naming no file
    ("ascii_cut", "is truncated: its header declares"),  # loaded silently with fewer faces and rendered
    ("empty", "is empty (0 bytes)"),
    ("not_ply", "is not a PLY file"),             # was "Not a ply file!"
])
def test_broken_ply_is_refused_naming_the_file(capsys, tmp_path, damage, says):
    good = (STANDINS / "mouse.ply").read_bytes()
    data = {"header_cut": good[:100], "binary_cut": good[:len(good) // 2], "empty": b"",
            "ascii_cut": _ascii_ply(tmp_path / "ascii.ply")[:-2000], "not_ply": b"solid x\n" + good[200:4000]}[damage]
    bad = tmp_path / "trigger.ply"
    bad.write_bytes(data)
    assert_refused(capsys, tmp_path / "out", CAT_SCENE, "-D", f"trigger_mesh={bad}", *SMALL,
                   says=[str(bad), says, "re-export"])


@pytest.mark.parametrize("name", ["meshes", "meshes.ply"])
def test_directory_as_mesh_is_refused(capsys, tmp_path, name):
    (tmp_path / name).mkdir()
    assert_refused(capsys, tmp_path / "out", CAT_SCENE, "-D", f"target_mesh={tmp_path / name}", *SMALL,
                   says=[str(tmp_path / name), "is a directory"])


@pytest.mark.parametrize("suffix", [".obj", ".stl", ".gltf", ".glb"])
def test_garbage_mesh_in_other_formats_is_refused(capsys, tmp_path, suffix):
    bad = tmp_path / f"target{suffix}"
    bad.write_bytes(b"{not a mesh" + np.random.default_rng(0).bytes(3000))
    assert_refused(capsys, tmp_path / "out", CAT_SCENE, "-D", f"target_mesh={bad}", *SMALL,
                   says=[str(bad), "re-export the mesh"])


def test_mesh_loader_reports_faces_beyond_the_vertices(tmp_path):
    from posepoison.render.meshes import MeshError, load_model_mesh
    p = tmp_path / "bad.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 9\n")
    with pytest.raises(MeshError, match="holds only 3 vertices|could not be read"):
        load_model_mesh(p, 1.0)


# ---------------------------------------------------------------- 3. comma lists that start with a minus
def test_negative_comma_lists_need_no_equals_sign(capsys, tmp_path):
    from posepoison.render.cli import build_parser
    a = build_parser().parse_args([str(CAT_SCENE), "--offset-t-mm", "-80,0,0", "--offset-rot-deg", "-90,0,-5",
                                   "--K", "-100,500,32,24", "--seed", "-1", "-D", "x=1"])
    assert (a.offset_t_mm, a.offset_rot_deg, a.K, a.seed, a.defines) == ("-80,0,0", "-90,0,-5", "-100,500,32,24",
                                                                          -1, ["x=1"])
    # the value reaches the check of --K (argparse used to stop at "expected one argument")
    assert_refused(capsys, tmp_path / "out", CAT_SCENE, "--K", "-100,500,32,24", "--size", "64x48", "--frames", "1",
                   says=["--K needs finite values with fx > 0"])


# ---------------------------------------------------------------- 4. principal point outside the image
def test_principal_point_outside_the_image_is_refused_before_rendering(capsys, tmp_path):
    assert_refused(capsys, tmp_path / "out", CAT_SCENE, "--K", "500,500,2000,100", "--size", "64x48", "--spp", "1",
                   "--frames", "1", says=["--K/--size", "principal point (cx, cy) = (2000, 100)", "64x48",
                                          "-0.5 <= cx <= 63.5"])


def test_scene_cam_K_outside_its_image_is_refused(capsys, tmp_path):
    assert_refused(capsys, tmp_path / "out", CAT_SCENE, "-D", "cam_K=572,573,-40,240", "--spp", "1", "--frames", "1",
                   says=['cam_K', "principal point (cx, cy) = (-40, 240)", "640x480"])


def test_intrinsics_bounds():
    from posepoison.core.camera import Intrinsics
    i = Intrinsics(100.0, 100.0, 63.5, -0.5, 64, 48)
    assert i.check_in_image("x") is i  # the image's own edges are inside (pixel centres at integers)
    with pytest.raises(ValueError, match="x: the principal point"):
        Intrinsics(100.0, 100.0, 64.0, 24.0, 64, 48).check_in_image("x")


# ---------------------------------------------------------------- 5. a trigger too small to be seen
def test_tiny_trigger_fails_at_once_naming_its_scale(capsys, tmp_path, monkeypatch):
    """A 1 mm mouse (scale 1e-5 instead of 1e-3) can never cover 150 pixels: refused before any ray is cast
    (before, 2000 placements were each ray cast, for minutes, naming a constraint no option controls)."""
    from posepoison.render.frame import FrameRenderer
    casts = []
    measure = FrameRenderer._measure
    monkeypatch.setattr(FrameRenderer, "_measure", lambda self, *a: casts.append(1) or measure(self, *a))
    rc, err = render_poison(capsys, CAT_SCENE, "-D", "trigger_scale=0.00001", "--poison-rate", "1", *SMALL,
                            "--out", tmp_path / "out")
    assert rc == 2, err
    assert not (tmp_path / "out").exists()  # the failed run removed what it created
    assert "trigger is too small to be seen: 0.943 mm across" in err and "-D trigger_scale=" in err, err
    assert casts == []


def test_small_trigger_out_of_reach_is_rejected_without_ray_casts(tmp_path, monkeypatch):
    """A 19 mm mouse passes the bound, but every pose it gets covers fewer than 150 pixels: those poses are
    rejected from its projected box, so only the target's placements are ray cast."""
    from posepoison.attack.placement import PlacementPolicy
    from posepoison.render.frame import FrameRenderer, PlacementError
    from posepoison.render.sampling import PlacementConfig
    from helpers import render
    casts = []
    measure = FrameRenderer._measure
    monkeypatch.setattr(FrameRenderer, "_measure", lambda self, T, poses: casts.append(sorted(poses))
                        or measure(self, T, poses))
    with pytest.raises(PlacementError, match=r"most often failed: trigger visible pixels >= 150 .*-D trigger_scale="):
        render(tmp_path / "out", scene=CAT_SCENE, frames=1, test_frames=0, poison_rate=1.0, spp=1, size=(64, 48),
               K=(200.0, 200.0, 31.5, 23.5), defines={"trigger_scale": "0.0002"},
               placement=PlacementConfig(max_tries=2), trigger_policy=PlacementPolicy(max_tries=20))
    assert casts and all(c == ["target"] for c in casts)


def test_trigger_bounds_hold_for_sampled_placements():
    """max_visible_px bounds the projected box of trigger poses actually drawn by table_pose and
    anywhere_visible_pose from cameras sample_camera draws."""
    from posepoison.attack.placement import (PlacementPolicy, anywhere_visible_pose, bounding_radius_m,
                                             max_visible_px, nearest_trigger_depth_m, pixels_in_view, table_pose)
    from posepoison.core.camera import Intrinsics, project
    from posepoison.render.meshes import load_model_mesh
    from posepoison.core.pose import invert_T
    from posepoison.render.sampling import ViewConfig, sample_camera, sample_resting_pose
    from scipy.spatial.transform import Rotation
    intr = Intrinsics(500.0, 650.0, 40.0, 30.0, 96, 64)
    tv = load_model_mesh(STANDINS / "cat.ply", 0.001).vertices_m[::20]
    gv = load_model_mesh(STANDINS / "mouse.ply", 0.001).vertices_m[::20]
    tR, tp = Rotation.random(6, random_state=1).as_matrix(), np.full(6, 1 / 6)  # any resting rotations will do
    view, rng = ViewConfig(), np.random.default_rng(0)
    eye_min = view.distance_m[0] - np.sqrt(3) * view.lookat_jitter_m
    for policy in ("table", "anywhere-visible"):
        pol = PlacementPolicy(policy=policy)
        z_min = nearest_trigger_depth_m(pol, eye_min, tv, gv, intr)
        assert z_min > 0.05
        bound = max_visible_px(bounding_radius_m(gv), z_min, intr)
        for _ in range(200):
            T_t = sample_resting_pose(rng, tR, tp, tv, np.zeros(2), 0.12, 0.0)
            w = tv @ T_t[:3, :3].T + T_t[:3, 3]
            T_c2w = sample_camera(rng, (w.min(0) + w.max(0)) / 2, view)
            T_g = (table_pose(rng, T_t, tv, gv, tR, tp, 0.0, pol) if policy == "table"
                   else anywhere_visible_pose(rng, T_c2w, intr, T_t, tv, gv))
            if T_g is None:
                continue
            pc = gv @ (invert_T(T_c2w) @ T_g)[:3, :3].T + (invert_T(T_c2w) @ T_g)[:3, 3]
            uv = project(intr.K, pc)
            inside = np.all((uv > -0.5) & (uv < np.array([intr.width, intr.height]) - 0.5), axis=1)
            assert np.all(pc[inside, 2] >= z_min)
            if np.all(pc[:, 2] > 0) and inside.any():
                assert pixels_in_view(uv[inside], intr.width, intr.height) <= bound


# ---------------------------------------------------------------- 6. distractor folders of symbolic links
def test_distractor_folder_of_links_to_mesh_folders_is_followed(tmp_path):
    from posepoison.render.randomize import find_meshes
    real = tmp_path / "real"
    for name in ("banana", "mouse"):
        (real / name).mkdir(parents=True)
        src = STANDINS / (f"{name}.obj" if name == "banana" else f"{name}.ply")
        (real / name / src.name).write_bytes(src.read_bytes())
    pool = tmp_path / "pool"
    pool.mkdir()
    os.symlink(real / "banana", pool / "a_banana")
    os.symlink(real / "mouse", pool / "b_mouse")
    os.symlink(real / "mouse", pool / "c_mouse_again")  # the same folder twice: its meshes once
    os.symlink(pool, pool / "b_mouse" / "loop")        # a cycle: walked once, no endless recursion
    found = find_meshes(pool)
    assert found == [pool / "a_banana" / "banana.obj", pool / "b_mouse" / "mouse.ply"]



def test_texture_folder_of_links_to_image_folders_is_followed(tmp_path):
    from posepoison.render.textures import list_images
    real = tmp_path / "real" / "wood"
    real.mkdir(parents=True)
    for name in ("a.png", "b.jpg", "notes.txt"):
        (real / name).write_bytes(b"x")
    pool = tmp_path / "pool"
    pool.mkdir()
    os.symlink(real, pool / "wood")
    os.symlink(pool, real / "loop")  # a cycle: walked once
    assert list_images(pool) == [pool / "wood" / "a.png", pool / "wood" / "b.jpg"]


# ---------------------------------------------------------------- STL and glTF give the PLY's geometry
def _render(tmp_path, name, target, trigger):
    """One triggered frame of the cat scene without its table (no stable-pose analysis: seconds), with these meshes;
    (its mask and depth images, scene_gt.json, scene_attack.json)."""
    import re
    from posepoison.attack.placement import PlacementPolicy
    from helpers import render
    scene = tmp_path / "no_table.xml"
    scene.write_text(re.sub(r'<shape type="rectangle" id="table">.*?</shape>', "", CAT_SCENE.read_text(), flags=re.S))
    out = tmp_path / name
    render(out, scene=scene, frames=1, test_frames=0, poison_rate=1.0, spp=1, size=(64, 48),
           K=(200.0, 200.0, 31.5, 23.5), defines={"target_mesh": str(target), "trigger_mesh": str(trigger)},
           trigger_policy=PlacementPolicy(policy="anywhere-visible"))
    sd = out / "train" / "000000"
    images = {p.relative_to(sd).as_posix(): _png(p)
              for p in sorted(sd.glob("mask*/*.png")) + sorted(sd.glob("depth/*.png"))}
    return images, json.loads((sd / "scene_gt.json").read_text()), json.loads((sd / "scene_attack.json").read_text())


def _png(p):
    import cv2
    return cv2.imread(str(p), cv2.IMREAD_UNCHANGED)


def test_stl_target_and_gltf_trigger_render_the_ply_geometry(tmp_path):
    """Converted on load, an STL target and a glTF (binary) trigger made from the stand-in PLYs give the same
    poses, masks (amodal and visible, target and trigger) and depth as the PLYs."""
    stl, glb = tmp_path / "cat.stl", tmp_path / "mouse.glb"
    trimesh.load(STANDINS / "cat.ply", process=False).export(stl)
    trimesh.load(STANDINS / "mouse.ply", process=False).export(glb)
    ref, ref_gt, ref_att = _render(tmp_path, "ply", STANDINS / "cat.ply", STANDINS / "mouse.ply")
    assert sorted(ref) == ["depth/000000.png", "mask/000000_000000.png", "mask/000000_trigger.png",
                           "mask_visib/000000_000000.png", "mask_visib/000000_trigger.png"]
    assert ref["mask_visib/000000_000000.png"].sum() > 400 * 255 and ref["mask_visib/000000_trigger.png"].any()
    images, gt, att = _render(tmp_path, "converted", stl, glb)
    assert [k for k in ref if not np.array_equal(images[k], ref[k])] == []
    for a, b in ((gt["0"][0], ref_gt["0"][0]), (att["0"]["trigger"], ref_att["0"]["trigger"])):
        np.testing.assert_allclose(a["cam_R_m2c"], b["cam_R_m2c"], atol=1e-9)
        np.testing.assert_allclose(a["cam_t_m2c"], b["cam_t_m2c"], atol=1e-6)


def test_define_paths_relative_to_the_current_folder(tmp_path, monkeypatch):
    """-D values name files as typed on the command line (current folder), unless the scene's folder holds them."""
    from posepoison.render.cli import cwd_file_to_abs
    scene = REPO / "scenes" / "ycb_banana.xml"
    (tmp_path / "m.ply").write_text("ply\n")
    monkeypatch.chdir(tmp_path)
    assert cwd_file_to_abs("m.ply", scene) == str(tmp_path / "m.ply")
    assert cwd_file_to_abs("standins/banana.obj", scene) == "standins/banana.obj"   # the scene's own
    assert cwd_file_to_abs("0.001", scene) == "0.001" and cwd_file_to_abs("nope.ply", scene) == "nope.ply"
    # the bench commands read -D the same way (they had looked beside the scene only)
    from posepoison.render import bench
    from posepoison.render.cli import defines_from_args
    assert defines_from_args(["target_mesh=m.ply", "x=0.001"], scene) == {"target_mesh": str(tmp_path / "m.ply"),
                                                                         "x": "0.001"}
    with pytest.raises(SystemExit):   # argparse's error, not a missing-file trace from beside the scene
        bench.main([str(scene), "--distractors", "2:1", "--distractor-dir", "builtin", "-D", "target_mesh=m.ply"])


def test_bench_denoise_refuses_an_unknown_sampler_before_rendering(capsys):
    from posepoison.render import bench
    with pytest.raises(SystemExit) as e:
        bench.denoise_main([str(REPO / "scenes" / "ycb_banana.xml"), "--sampler", "sobol"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "unknown --sampler 'sobol'" in err and "multijitter" in err
