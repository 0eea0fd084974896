"""The learnt segmentation (train-pose --model segmentation) and predict-pose --segmentation, on a tiny synthetic
BOP dataset."""
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
import synthetic_bop  # noqa: E402
from test_models_train import TINY, _exit_2, _settings  # noqa: E402

from posepoison.models import cli, data, segmentation as S, train as T  # noqa: E402
from posepoison.core import bop  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return synthetic_bop.build_dataset(tmp_path_factory.mktemp("seg") / "ds", n_frames=16, seed=0)


@pytest.fixture(scope="module")
def seg_run(dataset, tmp_path_factory):
    """A segmentation run trained on the 16 frames: (run folder, per-epoch history)."""
    s = _settings(dataset, tmp_path_factory.mktemp("segrun"), "segmentation", epochs=50, batch_size=8, lr=3e-3,
                  val_fraction=0.0, full_frame_prob=0.5, augment=False)
    return Path(s.out), T.train(s, progress=False, log=lambda *_: None)


@pytest.fixture(scope="module")
def df_run(dataset, tmp_path_factory):
    s = _settings(dataset, tmp_path_factory.mktemp("dfrun"), "densefusion", epochs=1)
    T.train(s, progress=False, log=lambda *_: None)
    return Path(s.out)


def test_paste_crop_undoes_crop_image():
    mask = np.zeros((48, 64), np.uint8)
    mask[10:30, 20:44] = 1
    box = data.box_from_mask(mask > 0, 1.5)
    back = data.paste_crop(data.crop_image(mask, box, 96, nearest=True).astype(np.float32), box, mask.shape) > 0.5
    assert S.mask_iou(back, mask > 0) > 0.97
    assert not back[:, :16].any() and not back[35:].any()  # nothing outside the crop box


def test_training_lowers_the_loss_and_segments_well_above_a_trivial_mask(dataset, seg_run):
    run, hist = seg_run
    assert hist[-1]["loss"] < 0.5 * hist[0]["loss"], [h["loss"] for h in hist]
    model, s = S.load_segmenter(run)
    refs = data.index_frames([dataset / "train"])
    r = S.mean_iou(model, refs, s.crop_size, s.crop_scale)
    masks = [data.load_frame(ref).mask for ref in refs]
    whole = np.mean([S.mask_iou(np.ones_like(m), m) for m in masks])  # the trivial mask: the whole image
    assert whole < 0.1 and r["n"] == 16
    assert r["miou"] > 0.5, r  # 0.64 measured; the whole image scores 0.02
    assert json.loads((run / "settings.json").read_text())["model"] == "segmentation"


def test_the_iou_entry_point_prints_the_mean(dataset, seg_run, capsys):
    run, _ = seg_run
    model, s = S.load_segmenter(run)
    want = S.mean_iou(model, data.index_frames([dataset / "train"]), s.crop_size, s.crop_scale)["miou"]
    assert S.main(["--ckpt", str(run), "--data", str(dataset / "train")]) == 0
    assert f"mean IoU {want:.4f} over 16 frames" in capsys.readouterr().out


def _rgb_key(rgb):
    return hashlib.sha1(np.ascontiguousarray(rgb).tobytes()).hexdigest()


def _rows(csv):
    """The results without their time column, which differs between runs."""
    return [(e.scene_id, e.im_id, e.obj_id, e.score, e.R.tolist(), e.t_mm.tolist()) for e in bop.read_results_csv(csv)]


@pytest.mark.parametrize("refine", ["none", "icp"])
def test_predict_with_segmentation_differs_from_oracle_only_through_the_mask(dataset, seg_run, df_run, tmp_path,
                                                                             monkeypatch, capsys, refine):
    run, _ = seg_run
    split = dataset / "train"
    oracle, learnt, fed = tmp_path / "oracle.csv", tmp_path / "learnt.csv", tmp_path / "fed.csv"
    base = ["--ckpt", str(df_run), "--data", str(split), "--refine", refine]
    assert cli.predict_main(base + ["--out", str(oracle)]) == 0
    assert "mask: oracle" in capsys.readouterr().err
    assert cli.predict_main(base + ["--out", str(learnt), "--segmentation", str(run)]) == 0
    err = capsys.readouterr().err
    assert f"mask: segmentation {run} (learnt)" in err and "the segmentation found nothing in" in err
    meta = json.loads((tmp_path / "learnt.predict.json").read_text())
    assert meta["mask"] == f"segmentation {run} (learnt)" and meta["poses"] == len(bop.read_results_csv(learnt)) > 0
    assert 0.0 < meta["mean_iou_vs_mask_visib"] <= 1.0
    assert _rows(learnt) != _rows(oracle)
    # the segmentation's path fed with the oracle masks gives the oracle's results exactly; frames where it finds
    # nothing get no pose
    refs = data.index_frames([split])
    masks = {_rgb_key(data.load_frame(r).rgb): data.load_frame(r).mask for r in refs}
    dropped = {refs[0].im_id, refs[5].im_id}
    empty = {_rgb_key(data.load_frame(r).rgb) for r in refs if r.im_id in dropped}
    monkeypatch.setattr(S, "predict_mask", lambda model, rgb, *_: np.zeros_like(masks[_rgb_key(rgb)])
                        if _rgb_key(rgb) in empty else masks[_rgb_key(rgb)])
    assert cli.predict_main(base + ["--out", str(fed), "--segmentation", str(run)]) == 0
    assert "the segmentation found nothing in 2 of 16 frames" in capsys.readouterr().err
    assert _rows(fed) == [r for r in _rows(oracle) if r[1] not in dropped]
    meta = json.loads((tmp_path / "fed.predict.json").read_text())
    assert meta["frames_not_segmented"] == 2 and meta["frames_without_pose"] == 2 and meta["mean_iou_vs_mask_visib"] == 14 / 16


def test_seg_candidates_with_one_candidate_is_the_plain_path_and_records_itself(dataset, seg_run, df_run, tmp_path,
                                                                              monkeypatch, capsys):
    """predict-pose --seg-candidates K fed the oracle mask as its only candidate gives the oracle mask's ICP poses
    exactly, counts the chosen mask's IoU, and says K in the .predict.json."""
    run, _ = seg_run
    split = dataset / "train"
    oracle, fed = tmp_path / "oracle.csv", tmp_path / "fed.csv"
    base = ["--ckpt", str(df_run), "--data", str(split), "--refine", "icp"]
    assert cli.predict_main(base + ["--out", str(oracle)]) == 0
    refs = data.index_frames([split])
    masks = {_rgb_key(data.load_frame(r).rgb): data.load_frame(r).mask for r in refs}
    monkeypatch.setattr(S, "predict_masks", lambda model, rgb, size, scale, k, **kw: [masks[_rgb_key(rgb)]])
    assert cli.predict_main(base + ["--out", str(fed), "--segmentation", str(run), "--seg-candidates", "3"]) == 0
    capsys.readouterr()
    assert _rows(fed) == _rows(oracle)
    meta = json.loads((tmp_path / "fed.predict.json").read_text())
    assert meta["seg_candidates"] == 3 and meta["mean_iou_vs_mask_visib"] == 1.0 and meta["frames_not_segmented"] == 0


class _RedSegmenter:
    """Stand-in network: foreground = the red pixels of its crop."""

    def __call__(self, x):
        img = x.numpy().astype(np.int16)
        fg = (img[:, 0] > 150) & (img[:, 1] < 80)
        logits = torch.from_numpy(np.stack([np.zeros(fg.shape), np.where(fg, 10.0, -10.0)], 1).astype(np.float32))
        return logits, torch.zeros(len(x), 0, *fg.shape[1:])


def test_candidates_start_from_each_coarse_component_largest_first():
    """The learnt segmentation's candidate masks: one per coarse component, the largest first (so the first is
    predict_mask's mask), repeats of one find dropped, none where nothing is red."""
    from posepoison.models import infer
    rgb = np.full((480, 640, 3), 90, np.uint8)
    rgb[100:200, 60:160] = (220, 30, 30)     # 100 x 100 px: the larger component
    rgb[300:360, 450:510] = (220, 30, 30)    # 60 x 60 px
    big, small = np.zeros((480, 640), bool), np.zeros((480, 640), bool)
    big[100:200, 60:160] = True
    small[300:360, 450:510] = True
    one = S.predict_masks(_RedSegmenter(), rgb, 128, 1.3, k=1)
    three = S.predict_masks(_RedSegmenter(), rgb, 128, 1.3, k=3)
    assert len(one) == 1 and np.array_equal(one[0], S.predict_mask(_RedSegmenter(), rgb, 128, 1.3))
    assert len(three) == 2 and S.mask_iou(three[0], big) > 0.98 and S.mask_iou(three[1], small) > 0.98
    boxes = infer.coarse_boxes(_RedSegmenter(), rgb, 128, 1.3, k=5)
    assert len(boxes) == 2 and np.array_equal(boxes[0], infer.detect_box(_RedSegmenter(), rgb, 128, 1.3))
    rgb1 = np.full_like(rgb, 90)
    rgb1[100:200, 60:160] = (220, 30, 30)
    assert len(S.predict_masks(_RedSegmenter(), rgb1, 128, 1.3, k=3)) == 1
    assert S.predict_masks(_RedSegmenter(), np.full_like(rgb, 90), 128, 1.3, k=3) == []


def test_tile_boxes_cover_the_image_at_half_tile_steps():
    """Tiles of side 320 on 640 x 480: x at 0, 160, 320, y at 0, 160 (flush with the bottom edge), 6 in all, every
    pixel inside one; an image smaller than a tile gets one tile at the origin; a side < 2 is refused."""
    from posepoison.models import infer
    boxes = infer.tile_boxes(640, 480, 320)
    assert [tuple(b) for b in boxes] == [(x, y, 320.0) for y in (0.0, 160.0) for x in (0.0, 160.0, 320.0)]
    covered = np.zeros((480, 640), bool)
    for x0, y0, side in boxes:
        covered[int(y0):int(y0 + side), int(x0):int(x0 + side)] = True
    assert covered.all()
    assert [tuple(b) for b in infer.tile_boxes(300, 200, 320)] == [(0.0, 0.0, 320.0)]
    assert [tuple(b) for b in infer.tile_boxes(700, 320, 320)][-1] == (380.0, 0.0, 320.0)
    with pytest.raises(ValueError, match="tile side"):
        infer.tile_boxes(640, 480, 1)


def test_tiled_coarse_pass_finds_a_target_too_small_for_the_letterboxed_one():
    """A 7 x 7 px red square in a 640 x 480 image is 1.4 px wide once letterboxed to 128 px (and blurred), so the
    coarse pass finds nothing; on 160-px tiles it is 5.6 px wide, found, and the fine passes from its box segment the
    square. A larger square found by both passes is one candidate, not two."""
    from posepoison.models import infer
    rgb = np.full((480, 640, 3), 90, np.uint8)
    rgb[300:307, 450:457] = (220, 30, 30)
    small = np.zeros((480, 640), bool)
    small[300:307, 450:457] = True
    net = _RedSegmenter()
    assert infer.coarse_boxes(net, rgb, 128, 2.0, k=3) == [] and S.predict_masks(net, rgb, 128, 1.3, k=3) == []
    boxes = infer.tiled_coarse_boxes(net, rgb, 128, 160, 2.0, k=3)
    assert len(boxes) == 1 and boxes[0][0] < 450 and boxes[0][0] + boxes[0][2] > 457
    masks = S.predict_masks(net, rgb, 128, 1.3, k=3, tile_px=160)
    assert len(masks) == 1 and S.mask_iou(masks[0], small) > 0.8
    rgb[100:200, 60:160] = (220, 30, 30)
    masks = S.predict_masks(net, rgb, 128, 1.3, k=3, tile_px=160)
    assert len(masks) == 2 and S.mask_iou(masks[1], small) > 0.8


def test_bad_segmentation_runs_exit_2(dataset, seg_run, df_run, tmp_path, capsys):
    run, _ = seg_run
    argv = ["--ckpt", df_run, "--data", dataset / "train", "--out", tmp_path / "p.csv", "--segmentation"]
    _exit_2(cli.predict_main, argv + [tmp_path / "nope"], capsys, "--segmentation", "nope does not exist")
    _exit_2(cli.predict_main, argv + [df_run], capsys, "is a densefusion run, not a segmentation run",
            "train-pose --model segmentation")
    _exit_2(cli.predict_main, ["--ckpt", run, "--data", dataset / "train", "--out", tmp_path / "p.csv"], capsys,
            "is a segmentation run; pass a pose run as --ckpt")
    _exit_2(S.main, ["--ckpt", df_run, "--data", dataset / "train"], capsys, "not a segmentation run")
    base = ["--ckpt", df_run, "--data", dataset / "train", "--out", tmp_path / "p.csv", "--locate-passes"]
    _exit_2(cli.predict_main, base + ["2"], capsys, "--locate-passes: densefusion takes its box from a mask")
    _exit_2(cli.predict_main, base + ["-1"], capsys, "--locate-passes must be a whole number >= 0")
    cand = ["--ckpt", df_run, "--data", dataset / "train", "--out", tmp_path / "p.csv", "--seg-candidates"]
    _exit_2(cli.predict_main, cand + ["3"], capsys, "--seg-candidates 3 picks among learnt masks",
            "add --segmentation SEG_RUN and --refine icp")
    _exit_2(cli.predict_main, cand + ["3", "--segmentation", run], capsys, "add --segmentation SEG_RUN and --refine icp")
    _exit_2(cli.predict_main, cand + ["0", "--segmentation", run, "--refine", "icp"], capsys,
            "--seg-candidates must be a whole number >= 1")
    icp = ["--segmentation", run, "--refine", "icp", "--seg-tiles"]
    _exit_2(cli.predict_main, cand + ["1"] + icp + ["320"], capsys, "--seg-tiles 320 adds candidate masks",
            "add --seg-candidates K (K >= 2)")
    _exit_2(cli.predict_main, cand + ["3"] + icp + ["8"], capsys, "--seg-tiles is a tile side in pixels, >= 16")
    resel = ["--ckpt", df_run, "--data", dataset / "train", "--out", tmp_path / "p.csv", "--icp-reselect"]
    _exit_2(cli.predict_main, resel + ["2"], capsys, "--icp-reselect 2 adds ICP rounds; add --refine icp")
    _exit_2(cli.predict_main, resel + ["-1", "--refine", "icp"], capsys, "--icp-reselect must be a whole number >= 0")
    cube = ["--ckpt", df_run, "--data", dataset / "train", "--out", tmp_path / "p.csv", "--icp-cube"]
    _exit_2(cli.predict_main, cube, capsys, "--icp-cube sets where ICP starts; add --refine icp")
    _exit_2(cli.predict_main, cube + ["--refine", "icp", "--icp-turns", "4"], capsys,
            "every quarter turn about x, y and z already; drop --icp-turns 4")
    assert not (tmp_path / "p.csv").exists() and not (tmp_path / "p.predict.json").exists()


def test_train_cli_trains_a_segmentation_run(dataset, tmp_path):
    out = tmp_path / "run"
    assert cli.train_main(["--model", "segmentation", "--data", str(dataset / "train"), "--out", str(out), *TINY]) == 0
    hist = [json.loads(l) for l in (out / "log.jsonl").read_text().splitlines()]
    assert len(hist) == 1 and "miou" in hist[0]["val"] and (out / "best.pt").exists()
    assert T.load_checkpoint(out)["settings"]["model"] == "segmentation"


class _PartFirstSegmenter:
    """Stand-in network: foreground = the red pixels of its crop, except on its first call (the coarse pass), where it
    sees only the top-left 60 % of the red square's side, as the learnt network under-segments small objects there."""

    def __init__(self):
        self.calls = 0

    def __call__(self, x):
        img = x[0].numpy().astype(np.int16)  # (3,S,S)
        fg = (img[0] > 150) & (img[1] < 80)
        if self.calls == 0 and fg.any():
            ys, xs = np.nonzero(fg)
            keep_y = np.arange(fg.shape[0])[:, None] <= ys.min() + 0.6 * (ys.max() - ys.min())
            keep_x = np.arange(fg.shape[1])[None, :] <= xs.min() + 0.6 * (xs.max() - xs.min())
            fg = fg & keep_y & keep_x
        self.calls += 1
        logits = torch.from_numpy(np.stack([np.zeros(fg.shape), np.where(fg, 10.0, -10.0)]).astype(np.float32))
        return logits[None], torch.zeros(1, 0, *fg.shape)


def test_a_wider_first_box_and_re_boxing_recover_an_object_the_coarse_pass_sees_in_part():
    rgb = np.full((480, 640, 3), 90, np.uint8)
    rgb[200:280, 300:380] = (220, 30, 30)  # an 80 x 80 px red square
    true = np.zeros((480, 640), bool)
    true[200:280, 300:380] = True
    # PVNet's two stages (a 1.3 box on the coarse part, one fine pass): the fine crop holds only part of the square
    two_stage = S.mask_iou(S.predict_mask(_PartFirstSegmenter(), rgb, 128, 1.3, coarse_scale=1.3, passes=1), true)
    m = _PartFirstSegmenter()
    full = S.predict_mask(m, rgb, 128, 1.3)  # the defaults: a 2.0 box, then re-boxed on the fine mask
    assert two_stage < 0.6, two_stage
    assert S.mask_iou(full, true) > 0.99 and m.calls == 1 + S.FINE_PASSES  # 1.0; one pass of 1.3: 0.54
    # nothing found by the coarse pass: an empty mask, no fine pass
    assert not S.predict_mask(_PartFirstSegmenter(), np.full_like(rgb, 90), 128).any()


def test_pvnet_locates_its_keypoint_crop_by_the_same_re_boxed_passes():
    """predict-pose --locate-passes N: PVNet's keypoint crop is the box the re-boxed passes find (the segmentation's
    code); 0 keeps the coarse pass's box, which here holds only part of the object."""
    from posepoison.models import data as D
    from posepoison.models.infer import locate
    rgb = np.full((480, 640, 3), 90, np.uint8)
    rgb[200:280, 300:380] = (220, 30, 30)
    mask0, box0 = locate(_PartFirstSegmenter(), rgb, 128, 1.3, passes=0)
    mask3, box3 = locate(_PartFirstSegmenter(), rgb, 128, 1.3, passes=3)
    assert mask0 is None and mask3.sum() == 80 * 80
    np.testing.assert_allclose(box3, D.box_from_bbox(300, 200, 80, 80, 1.3), atol=1e-6)   # centred, 1.3 x the square
    cover = lambda b: b[0] <= 300 and b[1] <= 200 and b[0] + b[2] >= 380 and b[1] + b[2] >= 280
    assert cover(box3) and not cover(box0)
    assert locate(_PartFirstSegmenter(), np.full_like(rgb, 90), 128, 1.3, passes=3) == (None, None)
