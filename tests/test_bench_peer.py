"""render-poison bench-peer: Blender's camera reproduces posepoison's (a Cycles silhouette of the target against
posepoison's exact amodal mask, with fx != fy and an off-centre principal point), and a missing bpy is a clear
error with exit 2."""
import sys

import numpy as np
import pytest

from posepoison.render import bench_peer


def test_missing_bpy_names_the_extra_and_exits_2(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "bpy", None)  # as if not installed: no spec to find
    assert not bench_peer.bpy_available()
    from posepoison.render.cli import main
    assert main(["bench-peer", "scenes/ycb_banana.xml", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "bpy is not installed" in err and "pip install 'posepoison[peer]'" in err
    assert not (tmp_path / "o").exists()  # refused before any work


def test_camera_params_put_the_principal_point_where_K_says():
    # square pixels, centred principal point: no shift; OpenCV's centre of a W-wide image is (W - 1) / 2
    p = bench_peer.blender_camera_params(100.0, 100.0, 31.5, 23.5, 64, 48)
    assert p["shift_x"] == 0 and p["shift_y"] == 0 and p["pixel_aspect_x"] == p["pixel_aspect_y"] == 1
    assert p["lens"] == pytest.approx(100.0 * 36.0 / 64)
    q = bench_peer.blender_camera_params(100.0, 120.0, 40.0, 20.0, 64, 48)
    assert q["shift_x"] < 0 and q["shift_y"] < 0  # principal point right of and above the centre
    assert q["pixel_aspect_x"] / q["pixel_aspect_y"] == pytest.approx(1.2)  # pixel width / height = fy / fx


@pytest.mark.skipif(not bench_peer.bpy_available(), reason="bpy (extra 'peer') is not installed")
def test_cycles_silhouette_matches_posepoisons_exact_mask(tmp_path):
    from posepoison.render.bench import pose_frame
    from posepoison.render.dataset_job import Job, RenderSettings
    W, H = 96, 72
    s = RenderSettings(scene="scenes/ycb_banana.xml", out=str(tmp_path / "ds"), spp=1, size=(W, H),
                       K=(110.0, 95.0, 52.3, 31.1), threads=1)
    fr = Job(s).renderer
    lights = bench_peer.record_lights(fr.ms)
    desc, arrays, intr = bench_peer.peer_inputs(fr)
    desc = {**desc, "shapes": [d for d in desc["shapes"] if d["name"] == "target"]}  # coverage of the target alone
    frames, masks = [], []
    for i in range(2):
        T_c2w, T_target = pose_frame(fr, s, i)
        frames.append(bench_peer.frame_for_cycles(T_c2w, {"target": T_target}, lights[-1]))
        masks.append(fr._measure(T_c2w, {"target": T_target})[1]["target"])
    renders = [{"name": f"f{i}", "frame": i, "spp": 64, "seed": i, "denoise": False} for i in range(2)]
    imgs, _, _ = bench_peer.run_cycles(tmp_path / "cy", desc, arrays, intr, frames, renders, 1, alpha=True)
    for i, exact in enumerate(masks):
        assert exact.sum() > 300  # the target is in view and large enough to measure an IoU on
        cov = imgs[f"f{i}"][..., 3]
        sil = cov > 0.5  # box filter 1 px wide: coverage of the pixel's square, > 0.5 where its centre is inside
        iou = (sil & exact).sum() / (sil | exact).sum()
        assert iou > 0.95, (i, iou)
        # a camera half a pixel off would move the silhouette's centroid by about that much
        ys, xs = np.nonzero(exact)
        yc, xc = np.nonzero(sil)
        assert abs(xs.mean() - xc.mean()) < 0.2 and abs(ys.mean() - yc.mean()) < 0.2
