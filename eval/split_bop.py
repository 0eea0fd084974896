"""Train/test splits of a BOP dataset of real frames, for the paper's protocol of training on poisoned real photographs.

    split-bop --data BOP_DIR --out OUT [--split test] [--test-fraction 0.2] [--seed 0] [--by frames|blocks]
              [--block-size 50] [--link] [--json PATH]

OUT gets train/<scene>/ and test/<scene>/ (the chosen frames' files and every scene_*.json filtered to them),
models/ and camera.json copied, and split.json (source, settings, the image ids of each side per scene). `--by
frames` draws round(f x N) frames at random from the seed (the paper's 8:2 split); `--by blocks` cuts each scene's
sorted frames into runs of `--block-size` and draws whole runs for the test side, so that test views are not
neighbours of training views in the recording. OUT is built in OUT.tmp-PID-* (poison-bop's locked temporary folder; one a killed run left is removed by the next)
and renamed at the end: a failure leaves no OUT.

split.json's "nearness" says how far the test side lies from the training side, per object: for each test pose the
training pose (any training frame of the same object) nearest by ADD, and the share of test poses that have one
within ADD < 0.1 d: the poses a network could score on by recognising a training frame again. Measured on linemod_cat
(786 frames, seed 0): frames 6.4 % (nearest training pose: median 25 deg, 27 mm away), blocks of 50 1.3 % (37 deg,
30 mm): its frames are far enough apart that the 8:2 split is no near-duplicate test.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

import numpy as np

from posepoison.core import bop

MODES = ("frames", "blocks")


def test_ids_by_frames(im_ids: list[int], test_fraction: float, rng: np.random.Generator) -> list[int]:
    """round(test_fraction x N) of `im_ids` drawn at random, sorted."""
    n = int(round(test_fraction * len(im_ids)))
    return sorted(int(i) for i in rng.choice(sorted(im_ids), size=n, replace=False))


def test_ids_by_blocks(im_ids: list[int], test_fraction: float, block_size: int,
                       rng: np.random.Generator) -> list[int]:
    """Whole runs of `block_size` consecutive (sorted) ids, round(test_fraction x number of runs) of them, sorted."""
    ids = sorted(int(i) for i in im_ids)
    blocks = [ids[k:k + block_size] for k in range(0, len(ids), block_size)]
    n = int(round(test_fraction * len(blocks)))
    chosen = rng.choice(len(blocks), size=n, replace=False)
    return sorted(i for b in chosen for i in blocks[int(b)])


def split_plan(scenes: dict[str, list[int]], test_fraction: float, by: str, seed: int,
               block_size: int = 50) -> dict[str, dict[str, list[int]]]:
    """{scene: {'train': ids, 'test': ids}}. `by` frames: one draw over every frame of every scene (sorted by
    scene, then id); blocks: runs of each scene drawn separately. One generator from `seed`."""
    if not 0.0 < test_fraction < 1.0:
        raise ValueError(f"--test-fraction {test_fraction} must lie strictly between 0 and 1 (0.2: the paper's 8:2)")
    if by not in MODES:
        raise ValueError(f"--by {by!r}: choose one of {', '.join(MODES)}")
    if block_size < 1:
        raise ValueError(f"--block-size {block_size} must be at least 1")
    rng = np.random.default_rng(seed)
    if by == "frames":
        keyed = [(s, i) for s in sorted(scenes) for i in sorted(scenes[s])]
        pick = set(test_ids_by_frames(list(range(len(keyed))), test_fraction, rng))
        test = {s: [i for k, (s2, i) in enumerate(keyed) if s2 == s and k in pick] for s in scenes}
    else:
        test = {s: test_ids_by_blocks(scenes[s], test_fraction, block_size, rng) for s in sorted(scenes)}
    plan = {s: {"train": sorted(set(scenes[s]) - set(test[s])), "test": test[s]} for s in sorted(scenes)}
    if not any(p["test"] for p in plan.values()) or not any(p["train"] for p in plan.values()):
        raise ValueError(f"{by} split with test fraction {test_fraction} leaves one side empty "
                         f"({sum(len(v) for v in scenes.values())} frames); change --test-fraction or --block-size")
    return plan


NEARNESS_POINTS = 500   # model points ADD is taken over here (a fixed stride over the vertices): shares move < 1 %


def nearest_training_poses(R_test, t_test, R_train, t_train, pts) -> tuple[np.ndarray, np.ndarray]:
    """For each of T test poses the nearest of the N training poses by ADD over `pts` (P,3) mm: (index (T,) int,
    ADD (T,) mm). R_* (T|N,3,3), t_* (T|N,3) mm, model -> camera."""
    from posepoison.core.metrics import add
    R_train, t_train = np.asarray(R_train, np.float64), np.asarray(t_train, np.float64)
    idx, dist = np.zeros(len(R_test), dtype=np.int64), np.zeros(len(R_test))
    for k, (R, t) in enumerate(zip(R_test, t_test)):
        d = add(np.broadcast_to(R, R_train.shape), np.broadcast_to(t, t_train.shape), R_train, t_train, pts)
        idx[k], dist[k] = int(np.argmin(d)), float(np.min(d))
    return idx, dist


def nearness(plan: dict, gts: dict, models_dir: Path) -> dict:
    """split.json's "nearness" (module header) of `plan` over `gts` ({scene: bop.read_scene_gt of it}): {obj_id:
    {n_test, seen_share, nearest ADD / rotation / translation medians}} over every labelled object with poses on
    both sides. ADD, not ADD-S, also for symmetric objects (a
    stricter count of what is seen)."""
    from posepoison.core.metrics import add_threshold_mm, rotation_error_deg
    poses = {"train": {}, "test": {}}
    for name, p in plan.items():
        gt = gts[name]
        for side in ("train", "test"):
            for im in p[side]:
                for g in gt[im]:
                    poses[side].setdefault(g.obj_id, []).append((g.R, g.t_mm))
    info = bop.read_models_info(models_dir)
    out = {}
    for obj in sorted(set(poses["train"]) & set(poses["test"])):
        verts = bop.read_model(models_dir, obj)[0]
        pts = verts[::max(1, len(verts) // NEARNESS_POINTS)]
        (Rs, ts), (Rr, tr) = (tuple(np.stack(c) for c in zip(*poses[side][obj])) for side in ("test", "train"))
        idx, d = nearest_training_poses(Rs, ts, Rr, tr, pts)
        thr = float(add_threshold_mm(float(info[obj]["diameter"])))
        out[str(obj)] = {"n_test": len(d), "n_train": len(Rr), "seen_share": float(np.mean(d < thr)),
                         "add_threshold_mm": thr, "nearest_add_mm_median": float(np.median(d)),
                         "nearest_rot_deg_median": float(np.median(rotation_error_deg(Rs, Rr[idx]))),
                         "nearest_t_mm_median": float(np.median(np.linalg.norm(ts - tr[idx], axis=1)))}
    return out


def split_dataset(data, out, split: str | None = None, test_fraction: float = 0.2, by: str = "frames",
                  seed: int = 0, block_size: int = 50, link: bool = False) -> dict:
    """Write OUT (see the module header) from the split folder `split` of BOP dataset `data`; returns split.json."""
    root, out = Path(data), Path(out)
    split, scenes_found = bop.resolve_split(root, split)
    if out.exists() and any(out.iterdir()):
        raise ValueError(f"{out} exists and is not empty; choose a new --out or remove it")
    if not (root / "models" / "models_info.json").exists():
        raise ValueError(f"{root}/models/models_info.json does not exist: --data must be a BOP dataset folder")
    scene_dirs = {str(sd.relative_to(root / split)): sd for sd in scenes_found}
    gts = {name: bop.read_scene_gt(sd) for name, sd in scene_dirs.items()}
    scenes = {name: sorted(gt) for name, gt in gts.items()}
    plan = split_plan(scenes, test_fraction, by, seed, block_size)
    info = {"format": "posepoison-split-bop/1", "source": str(root.resolve()), "split": split,
            "settings": {"test_fraction": test_fraction, "by": by, "seed": seed, "block_size": block_size,
                         "link": link},
            "counts": {side: sum(len(p[side]) for p in plan.values()) for side in ("train", "test")},
            "nearness": nearness(plan, gts, root / "models"), "scenes": plan}
    from posepoison.render.poison_bop import make_tmp_dir, publish_tmp_dir, remove_stale_temps
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(out)
    tmp, lock_fd = make_tmp_dir(out)  # locked while in use: a later run removes it only once this one is gone
    try:
        shutil.copytree(root / "models", tmp / "models")
        if (root / "camera.json").exists():
            shutil.copyfile(root / "camera.json", tmp / "camera.json")
        for name, p in plan.items():
            for side in ("train", "test"):
                bop.write_scene_subset(scene_dirs[name], tmp / side / name, p[side], link=link)
        bop.write_json_atomic(tmp / "split.json", info)
        publish_tmp_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        os.close(lock_fd)
    return info


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="split-bop", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--data", required=True, help="BOP dataset folder (models/, a split folder of scenes)")
    ap.add_argument("--out", required=True, help="new dataset folder with train/ and test/ (must not exist or be empty)")
    ap.add_argument("--split", default=None, help="split folder to divide (default: the dataset's only split)")
    ap.add_argument("--test-fraction", type=float, default=0.2, help="share of frames for test/ (0.2: the paper's 8:2)")
    ap.add_argument("--by", choices=MODES, default="frames",
                    help="frames: a random draw of frames; blocks: whole runs of consecutive frames")
    ap.add_argument("--block-size", type=int, default=50, help="--by blocks: frames per run")
    ap.add_argument("--seed", type=int, default=0, help="seed of the draw")
    ap.add_argument("--link", action="store_true", help="hard-link the image files instead of copying them")
    ap.add_argument("--json", default=None, metavar="PATH", help="also write split.json's content to PATH")
    ap.add_argument("--quiet", action="store_true", help="nothing but errors and the summary line (it has no "
                    "progress lines)")
    return ap


def main(argv=None) -> int:
    from posepoison.render.cli_common import json_path_error, write_json
    p = build_parser()
    a = p.parse_args(argv)
    if json_path_error(a.json):
        p.error(json_path_error(a.json))
    try:
        info = split_dataset(a.data, a.out, a.split, a.test_fraction, a.by, a.seed, a.block_size, a.link)
    except (ValueError, FileNotFoundError) as e:
        print(f"split-bop: error: {e}", file=sys.stderr)
        return 2
    print(f"split-bop: {a.out}: train {info['counts']['train']} frames, test {info['counts']['test']} "
          f"({a.by}, seed {a.seed})")
    for obj, n in info["nearness"].items():
        print(f"  object {obj}: {100 * n['seen_share']:.1f} % of its {n['n_test']} test poses lie within ADD 0.1 d "
              f"of a training pose (nearest: median {n['nearest_add_mm_median']:.1f} mm ADD, "
              f"{n['nearest_rot_deg_median']:.1f} deg, {n['nearest_t_mm_median']:.1f} mm)")
    if a.json:
        write_json(a.json, info, a.quiet)
    return 0


if __name__ == "__main__":
    sys.exit(main())
