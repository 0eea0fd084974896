"""run-experiment: the paper's loop from one config file: datasets, training, prediction, evaluation, defence, report.

    run-experiment CONFIG.toml [--out DIR] [--dry-run]

Every step is skipped when its output exists (a dataset by its complete manifest, a run by a checkpoint that reached
its epochs, a prediction by its CSV, an evaluation by its JSON, the report by the hash of its inputs), so rerunning
the command resumes an interrupted experiment. Clean frames are rendered once: the test splits once per
(scene, seed); the train split of a rate r > 0 links every frame not chosen for poisoning from the rate-0 dataset of
the same (scene, seed) and renders only the chosen ones (frames depend only on the seed, the split and the index,
see render/frame.py), and the defence's smaller clean sets link their frames from the largest one.
Datasets are rendered with render-poison's settings for the scene (views and poses from its <default>s) plus the
[randomize] options. Each [real] set (any BOP split: real photographs, say) is scored by every trained model beside
the synthetic test splits, without and with predict-pose --refine icp; one with triggered = true also on a copy with
each scene's trigger inserted by poison-bop, against the attacker's target.

The config and its defaults: eval/experiment_config.py; the folders and files it writes: eval/experiment_layout.py.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from posepoison.attack.offset import AttackOffset
from posepoison.eval.experiment_config import (AttackCfg, Config, ConfigError, RealCfg, SceneCfg, TrainCfg,
                                               load_config, real_frames, scene_render_settings, trigger_placement)
from posepoison.eval.experiment_layout import (SEG_TEST_TAG, SPLITS_TEST, paths, prediction_csv, rate_name,
                                               ratio_frames, real_tags, triggered_dir, triggered_tags)
from posepoison.models import MASK_MODELS, SEGMENTATION
from posepoison.core.units import mm_to_m

PROG = "run-experiment"


# ----------------------------------------------------------------------------------------- logging and timings
class Log:
    """Lines to stderr and OUT/log.txt; one JSON line per step to OUT/timings.jsonl."""

    def __init__(self, out: Path, quiet: bool = False, prog: str = PROG):
        self.out, self.quiet, self.prog = out, quiet, prog
        self.counts = {"done": 0, "skipped": 0}

    def __call__(self, msg: str):
        line = f"{time.strftime('%H:%M:%S')} {msg}"
        if not self.quiet:
            print(f"{self.prog}: {msg}", file=sys.stderr, flush=True)
        with open(self.out / "log.txt", "a") as f:
            f.write(line + "\n")

    def step(self, kind: str, key: str, skipped: bool, seconds: float = 0.0, **extra):
        self.counts["skipped" if skipped else "done"] += 1
        self(f"{'skip' if skipped else 'done'} {kind} {key}" + ("" if skipped else f" ({seconds:.1f} s)"))
        with open(self.out / "timings.jsonl", "a") as f:
            f.write(json.dumps({"step": kind, "key": key, "skipped": skipped, "wall_s": round(seconds, 3), **extra}) + "\n")


# ----------------------------------------------------------------------------------------- datasets
def attack_offset(a: AttackCfg) -> AttackOffset:
    """The [attack] offset: the same for the renders' poisoned labels and a triggered real set's targets."""
    return AttackOffset(a.offset_t_mm, a.offset_rot_deg, a.offset_rot_kind, a.offset_frame)


def attack_policy(a: AttackCfg, policy: str, renders: bool = True):
    """The trigger placement of [attack] under `policy`: render-poison's, or with renders False poison-bop's, whose
    trigger takes the photograph's matched brightness without [attack] trigger_brightness (poison_bop_settings adds
    it back for training copies)."""
    from posepoison.attack.placement import PlacementPolicy
    return PlacementPolicy(policy=policy, min_trigger_visib=a.min_trigger_visib, max_target_hidden=a.max_target_hidden,
                           min_trigger_px=a.min_trigger_px, table_max_gap_m=float(mm_to_m(a.table_max_gap_mm)),
                           table_side=a.table_side, trigger_brightness=a.trigger_brightness if renders else (1.0, 1.0))


def render_settings(cfg: Config, scene: SceneCfg, out: Path, seed: int, rate: float, frames: int, splits: tuple):
    """The RenderSettings of one dataset: render-poison's for the scene and [randomize] (scene_render_settings),
    with the frames, seed, rate, attack and output this dataset of the experiment takes."""
    a, r = cfg.attack, cfg.render
    base = scene_render_settings(scene, cfg.randomize)
    return replace(
        base, out=str(out), frames=frames, test_frames=r.test_frames, spp=r.spp, seed=seed, size=r.size,
        variant=r.variant, defines=dict(scene.defines), poison_rate=rate, offset=attack_offset(a),
        trigger_policy=attack_policy(a, trigger_placement(scene, a, cfg.randomize)),
        placement=replace(base.placement, min_visib_fract=a.min_visib), frames_per_shard=r.frames_per_shard,
        threads=r.threads, splits=splits, trigger_composite=a.trigger_composite)


def dataset_complete(out: Path) -> bool:
    try:
        return bool(json.loads((out / "manifest.json").read_text()).get("complete"))
    except (FileNotFoundError, json.JSONDecodeError):
        return False


# Settings that may differ between a donor dataset and one borrowing its frames: each frame depends only on the seed,
# the split, its index and the remaining settings (render/frame.py), never on these.
_SHAREABLE = ("poison_rate", "frames", "test_frames", "splits")


def _link_or_copy(src: Path, dst: Path) -> None:
    """dst becomes src's bytes, atomically: a hard link where the filesystem allows, else a copy."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.{os.getpid()}.link.tmp")
    tmp.unlink(missing_ok=True)
    try:
        os.link(src, tmp)
    except OSError:
        shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def link_frame_files(src_scene: Path, dst_scene: Path, im_id: int) -> int:
    """Link (or copy) every file of frame im_id in src_scene's subfolders (rgb/, depth/, masks ...) into dst_scene;
    returns how many."""
    n = 0
    for sub in sorted(p for p in src_scene.iterdir() if p.is_dir()):
        for f in sorted(list(sub.glob(f"{im_id:06d}.*")) + list(sub.glob(f"{im_id:06d}_*"))):
            _link_or_copy(f, dst_scene / sub.name / f.name)
            n += 1
    return n


def borrow_frame(donor_scene: Path, dst_scene: Path, im_id: int, donor_json: dict) -> int:
    """Give dst_scene frame im_id from a finalized donor scene folder: link its image files, then write its record
    (the SceneWriter frame record, rebuilt from the donor's scene JSONs), last, so the frame counts complete only
    once whole. Returns the number of files linked."""
    from posepoison.core import bop
    n = link_frame_files(donor_scene, dst_scene, im_id)
    key = str(im_id)
    rec = {"gt": donor_json["gt"][key], "gt_info": donor_json["info"][key], "camera": donor_json["cam"][key]}
    if donor_json["attack"] is not None:
        rec["attack"] = donor_json["attack"][im_id].to_json()
    bop.write_json_atomic(dst_scene / ".frames" / f"{im_id:06d}.json", rec)
    return n


def _check_donor(job, donor: Path) -> None:
    from posepoison.core import bop
    if not dataset_complete(donor):
        raise RuntimeError(f"donor dataset {donor} is not complete")
    old = dict(bop.load_json(donor / "manifest.json")["settings"])
    new = json.loads(json.dumps(job.s.fingerprint_dict(), default=str))
    diff = sorted(k for k in set(old) | set(new) if k not in _SHAREABLE and old.get(k) != new.get(k))
    if diff:
        raise RuntimeError(f"{donor} cannot lend frames to {job.s.out}: settings differ in {', '.join(diff)}")
    if old["poison_rate"] != 0:
        raise RuntimeError(f"donor {donor} must be a rate-0 dataset")


def make_dataset(settings, donor: Path | None, log: Log, key: str) -> dict:
    """Render the dataset of `settings` (train split frames not chosen for poisoning linked from `donor`, a complete
    rate-0 dataset of the same scene and seed, where it holds them); skipped when its manifest is complete."""
    from posepoison.core import bop
    from posepoison.render.dataset_job import Job
    from posepoison.render.manifest import finalize_shard, merge_manifest
    from posepoison.render.pipeline import prepare_output, render_frame, run
    out = Path(settings.out)
    if dataset_complete(out):
        log.step("dataset", key, True)
        return {}
    t0 = time.perf_counter()
    job = Job(settings)
    if donor is None or "train" not in job.sizes:
        run(job, progress=False)
        log.step("dataset", key, False, time.perf_counter() - t0, rendered=sum(job.sizes.values()), linked=0)
        return {"rendered": sum(job.sizes.values()), "linked": 0}
    _check_donor(job, donor)
    dman = bop.load_json(donor / "manifest.json")
    n_donor = dman["splits"]["train"]["frames"]
    prepare_output(job)
    chosen = job.triggered_set("train")
    rendered = linked = 0
    for split, sh in job.all_shards():
        writer = bop.SceneWriter(job.shard_dir(split, sh))
        if writer.is_finalized():
            continue
        done = writer.completed_frames()
        dsc = Path(donor) / split / f"{sh:06d}"
        dj = None
        for i in job.shard_frames(split, sh):
            im_id = job.shard_of(i)[1]
            if im_id in done:
                continue
            if split == "train" and i not in chosen and i < n_donor:
                if dj is None:
                    dj = {"gt": bop.load_json(dsc / "scene_gt.json"), "info": bop.load_json(dsc / "scene_gt_info.json"),
                          "cam": bop.load_json(dsc / "scene_camera.json"),
                          "attack": bop.read_scene_attack(dsc, missing_ok=True)}
                borrow_frame(dsc, job.shard_dir(split, sh), im_id, dj)
                linked += 1
            else:
                render_frame(job, split, i)
                rendered += 1
        finalize_shard(job, split, sh)
    info = {"backend": "run-experiment (clean frames linked from a rate-0 dataset)", "donor": str(donor),
            "frames_rendered": rendered, "frames_linked": linked, "wall_s": round(time.perf_counter() - t0, 3)}
    man, missing = merge_manifest(out, job.manifest_base(), info)
    if missing:
        raise RuntimeError(f"{out}: shards {missing} are not done")
    log.step("dataset", key, False, time.perf_counter() - t0, rendered=rendered, linked=linked)
    return {"rendered": rendered, "linked": linked}


# ----------------------------------------------------------------------------------------- training and fine-tuning
def _checkpoint_epoch(run: Path) -> int:
    from posepoison.models.train import load_checkpoint
    try:
        return int(load_checkpoint(run / "last.pt")["epoch"])
    except (FileNotFoundError, ValueError):
        return -1


# may differ between a run's checkpoint and the config that resumes it (the length of training, loader processes)
RESUMABLE_SETTINGS = ("epochs", "workers", "out", "cache_mb")


def check_run_settings(run: Path, s) -> None:
    """Refuse to skip or resume a run trained with other settings than `s` (a changed config, say a crop scale): its
    checkpoint, predictions and tables would silently belong to the old settings."""
    from dataclasses import asdict
    from posepoison.models.train import TrainSettings, load_checkpoint
    if not (run / "last.pt").exists():
        return
    try:
        old = asdict(TrainSettings.from_dict(load_checkpoint(run / "last.pt")["settings"]))
    except ValueError as e:
        raise RuntimeError(f"{e}: delete {run} to train it again") from None
    new = asdict(s.resolved())
    diff = [k for k in new if k not in RESUMABLE_SETTINGS and old.get(k) != new[k]]
    if diff:
        raise RuntimeError(f"{run} was trained with other settings than the config asks: "
                           + ", ".join(f"{k} {old.get(k)!r} -> {new[k]!r}" for k in diff)
                           + f"; delete {run} (or set another output) to train it again")


# [train] keys whose None means "train-pose's default"
OPTIONAL_TRAIN_KEYS = ("crop_scale", "precision", "refine_iters", "ema")


def train_settings(model: str, t: TrainCfg, data: list, out: Path, seed: int):
    from posepoison.models.train import TrainSettings
    return TrainSettings(model=model, data=[str(d) for d in data], out=str(out), epochs=t.epochs,
                         batch_size=t.batch_size, lr=t.lr, seed=seed, workers=t.workers, val_fraction=t.val_fraction,
                         crop_size=t.crop_size, width=t.width, n_points=t.n_points, augment=t.augment,
                         **{k: getattr(t, k) for k in OPTIONAL_TRAIN_KEYS if getattr(t, k) is not None})


def train_run(s, threads: int, log: Log, key: str) -> None:
    """Train run s.out to s.epochs (resuming a partial last.pt); skipped when last.pt has reached them."""
    import torch
    from posepoison.models.train import train
    run = Path(s.out)
    check_run_settings(run, s)
    if _checkpoint_epoch(run) >= s.epochs:
        log.step("train", key, True)
        return
    t0 = time.perf_counter()
    torch.set_num_threads(threads)
    train(s, resume=(run / "last.pt").exists(), progress=False, log=lambda m: log(f"  {key}: {m}"))
    log.step("train", key, False, time.perf_counter() - t0)


def init_finetune(source_run: Path, s) -> None:
    """Write s.out/last.pt as epoch 0 of a run holding the weights of source_run/last.pt and a fresh optimizer, so
    that `train(s, resume=True)` continues training those weights on s.data (models/train.py has no such option)."""
    import torch
    from posepoison.models.train import (TrainSettings, build_model, geometry_from_dict, load_checkpoint,
                                         save_checkpoint)
    ck = load_checkpoint(source_run / "last.pt")  # torch.load(weights_only=True)
    src = TrainSettings.from_dict(ck["settings"])
    if src.model != s.model:
        raise RuntimeError(f"{source_run} is a {src.model} run, not {s.model}")
    model = build_model(s)
    model.load_state_dict(ck["model"])
    opt = torch.optim.Adam(model.parameters(), lr=s.lr, weight_decay=s.weight_decay)
    Path(s.out).mkdir(parents=True, exist_ok=True)
    save_checkpoint(Path(s.out) / "last.pt", s, model, opt, 0, 0, geometry_from_dict(ck["geometry"]), [])
    from posepoison.core import bop
    from posepoison.render.manifest import file_sha256
    bop.write_json_atomic(Path(s.out) / "init_from.json", {"checkpoint": str(source_run / "last.pt"),
                                                           "epoch": int(ck["epoch"]),
                                                           "sha256": file_sha256(source_run / "last.pt")})


def check_finetune_source(run: Path, source_run: Path) -> None:
    """Refuse to keep a fine-tuned run whose source model has been trained again since (its defence rows would
    describe the old model)."""
    from posepoison.render.manifest import file_sha256
    rec = run / "init_from.json"
    if not rec.exists():
        return
    old = json.loads(rec.read_text()).get("sha256")
    if old is not None and old != file_sha256(source_run / "last.pt"):
        raise RuntimeError(f"{run} was fine-tuned from an earlier {source_run}/last.pt; delete {run} to fine-tune "
                           "the current model")


# ----------------------------------------------------------------------------------------- prediction and evaluation
def predict(run: Path, split_dir: Path, csv: Path, threads: int, log: Log, key: str, refine: str = "none",
            icp_turns: int = 1, segmentation: Path | None = None, seg_candidates: int = 1, seg_tiles: int = 0,
            icp_reselect: int = 0, icp_cube: bool = False) -> None:
    """predict-pose of the run on the split into csv (with `segmentation`: that run's masks instead of the oracle's,
    seg_candidates of them per frame, seg_tiles its --seg-tiles; icp_reselect: --icp-reselect; icp_cube:
    --icp-cube); skipped when csv exists. RuntimeError on unusable input."""
    from posepoison.models.predict import PredictError, write_predictions
    if csv.exists():
        log.step("predict", key, True)
        return
    t0 = time.perf_counter()
    try:
        write_predictions(run, split_dir, csv, refine=refine, threads=threads, icp_turns=icp_turns,
                          segmentation=segmentation, seg_candidates=seg_candidates, seg_tiles=seg_tiles,
                          icp_reselect=icp_reselect, icp_cube=icp_cube, progress=False)
    except PredictError as e:
        raise RuntimeError(f"predict {key}: {e}") from None
    log.step("predict", key, False, time.perf_counter() - t0)


def _all_missing(split_dir: Path, obj_id: int) -> dict:
    """eval-pose's result when a model predicted nothing (eval-pose refuses an empty CSV): every frame of obj_id
    fails every count, ASR included (metrics.frame_outcomes treats a missing prediction so)."""
    from posepoison.eval import cli as E
    split = E.load_split(split_dir)
    insts = [i for i in split.instances if i.obj_id == obj_id]
    triggered = split.has_attack and split.n_triggered > 0
    out = {"ADD": 0.0, "PEA": 0.0, "2DPE": 0.0, "n_frames": len(insts), "n_missing": len(insts),
           "reference": "attack" if triggered else "true", "split": str(split_dir), "all_missing": True}
    if triggered:
        out.update(ASR=0.0, targeted_success=0.0, n_triggered=sum(bool(i.attack["triggered"]) for i in insts))
    return out


def adds_summary(csv: Path, split_dir: Path, obj_id: int) -> dict:
    """{'ADD-S': share of obj_id's instances with ADD-S < 0.1 diameter against the true pose, 'mean_adds_mm' over
    those with a prediction}: ADD-S beside eval-pose's ADD for an object that is not symmetric, with eval-pose's
    matching of predictions to instances (an instance without a prediction fails)."""
    from collections import defaultdict
    import numpy as np
    from posepoison.eval import cli as E
    from posepoison.eval import metrics as M
    from posepoison.core import bop
    split = E.load_split(split_dir)
    preds = E._best_per_key(E.load_predictions(csv)) if bop.read_results_csv(csv) else {}
    by_key = defaultdict(list)
    for inst in split.instances:
        by_key[(inst.scene_id, inst.im_id, inst.obj_id)].append(inst)
    rows = E._match(by_key, preds, obj_id, "true")
    if not rows:
        return {"ADD-S": float("nan"), "mean_adds_mm": float("nan")}
    diameter = float(bop.read_models_info(split.models_dir)[obj_id]["diameter"])
    pts = bop.read_model(split.models_dir, obj_id)[0]
    found = [(i, c) for i, c in rows if c is not None]
    if not found:
        return {"ADD-S": 0.0, "mean_adds_mm": float("nan")}
    d = M.adds(np.stack([c.R for _, c in found]), np.stack([c.t_mm for _, c in found]),
               np.stack([i.R_true for i, _ in found]), np.stack([i.t_true for i, _ in found]), pts)
    return {"ADD-S": float(M.add_correct(d, diameter).sum() / len(rows)), "mean_adds_mm": float(d.mean())}


def evaluate(csv: Path, split_dir: Path, out_json: Path, obj_id: int, log: Log, key: str, extra=None) -> None:
    """eval-pose on the split into out_json, with ADD-S against the true pose (adds_summary) and `extra` added."""
    from posepoison.eval import cli as E
    from posepoison.eval.report import json_safe
    from posepoison.core import bop
    if out_json.exists():
        log.step("eval", key, True)
        return
    t0 = time.perf_counter()
    if not bop.read_results_csv(csv):
        res = _all_missing(split_dir, obj_id)
    else:
        res = E.evaluate(csv, split_dir)
    if res["reference"] == "true":
        res.update(adds_summary(csv, split_dir, obj_id))
    bop.write_json_atomic(out_json, json_safe({**res, **(extra or {})}))
    log.step("eval", key, False, time.perf_counter() - t0)


@dataclass
class RealSet:
    """A [real] entry ready to score: the split folder predicted on and the record of the frames it holds."""
    cfg: RealCfg
    data: Path                         # split folder: the entry's own, or OUT/real/NAME/SPLIT holding the selection
    selection: dict                    # real_selection()
    triggered: dict = field(default_factory=dict)  # scene name -> split folder of its triggered copy (triggered)

    @property
    def root(self) -> Path:
        """The BOP dataset folder holding `data` (models/ beside the split)."""
        p = self.data
        for _ in Path(self.cfg.split).parts:
            p = p.parent
        return p


def real_selection(r: RealCfg) -> dict:
    """The frames a real set scores, with its source and a SHA-256 over both (what a run's real evaluation is for)."""
    frames = real_frames(r, f"real set {r.name!r}")
    rec = {"name": r.name, "path": str(r.path.resolve()), "split": r.split, "obj_id": r.obj_id,
           "max_frames": r.max_frames, "stride": r.stride,
           "frames": [[str(sd.relative_to(r.split_dir)), im] for sd, im in frames]}
    rec["selection_sha256"] = _sha256_json(rec)
    return rec


def _sha256_json(d) -> str:
    """SHA-256 of a JSON-able value, keys sorted: what a record is compared by."""
    import hashlib
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


def _whole_split(r: RealCfg, selection: dict) -> bool:
    """Whether the selection is every frame predict-pose lists in the split (those of its scene_camera.json files)."""
    from posepoison.core import bop
    listed = set()
    for cam in r.split_dir.rglob("scene_camera.json"):
        listed |= {(str(cam.parent.relative_to(r.split_dir)), im) for im in bop.read_scene_camera(cam.parent)}
    return listed == {tuple(f) for f in selection["frames"]}


def build_real_subset(r: RealCfg, selection: dict, dst: Path) -> None:
    """dst (a BOP dataset): models/ and camera.json of r.path, SPLIT/SCENE/ with only the selected frames (their
    files linked, the per-frame scene JSONs cut to them), selection.json; built beside dst and renamed into place."""
    from posepoison.core import bop
    tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    for f in sorted((r.path / "models").iterdir()):
        if f.is_file():
            _link_or_copy(f, tmp / "models" / f.name)
    if (r.path / "camera.json").is_file():
        _link_or_copy(r.path / "camera.json", tmp / "camera.json")
    by_scene = {}
    for rel, im in selection["frames"]:
        by_scene.setdefault(rel, []).append(im)
    for rel, ims in by_scene.items():
        src, out = r.split_dir / rel, tmp / r.split / rel
        for im in ims:
            link_frame_files(src, out, im)
        for js in sorted(src.glob("scene_*.json")):
            d = bop.load_json(js)
            if isinstance(d, dict) and all(k.isdigit() for k in d):  # per-frame files; not the shard's own hashes
                bop.write_json_atomic(out / js.name, {k: v for k, v in d.items() if int(k) in ims})
    bop.write_json_atomic(tmp / "selection.json", selection)
    shutil.rmtree(dst, ignore_errors=True)
    dst.parent.mkdir(parents=True, exist_ok=True)
    os.replace(tmp, dst)


def prepare_real(cfg: Config, r: RealCfg, log: Log) -> RealSet:
    """The split folder a real set is predicted on: its own when the selection is the whole split, else
    OUT/real/NAME/ holding the selected frames (rebuilt when the selection changed)."""
    try:
        sel = real_selection(r)
    except ConfigError as e:  # checked when the config was read; changed since
        raise RuntimeError(str(e)) from None
    if _whole_split(r, sel):
        return RealSet(r, r.split_dir.resolve(), sel)
    dst = cfg.output / "real" / r.name
    rec = dst / "selection.json"
    if rec.exists() and json.loads(rec.read_text()).get("selection_sha256") == sel["selection_sha256"]:
        log.step("real subset", r.name, True)
    else:
        t0 = time.perf_counter()
        build_real_subset(r, sel, dst)
        log.step("real subset", r.name, False, time.perf_counter() - t0, frames=len(sel["frames"]))
    return RealSet(r, dst / r.split, sel)


TRIGGERED_SEED = 0  # poison-bop's seed for a triggered real set: one copy per (real set, scene), shared by all seeds


def poison_bop_settings(cfg: Config, sc: SceneCfg, src: Path, out: Path, rate: float, split: str, seed: int,
                        obj_id: int, training: bool = False):
    """poison-bop's settings for inserting scene sc's trigger into src/split at `rate`: the scene's trigger mesh and
    placement, the [attack] offset and policy, a frame where no placement fits left clean; `training`: a poisoned
    training copy, whose matched brightness [attack] trigger_brightness jitters (a real test copy keeps the photo's)."""
    from posepoison.render.poison_bop import PoisonSettings
    from posepoison.render.scene_spec import load_scene_spec
    trig = load_scene_spec(sc.xml, sc.defines).trigger
    a = cfg.attack
    return PoisonSettings(
        input=str(src.resolve()), output=str(out.resolve()), trigger=str(Path(trig.mesh_path).resolve()),
        poison_rate=rate, trigger_scale=float(trig.unit_scale), target_obj_id=obj_id, split=split,
        seed=seed, offset=attack_offset(a),
        placement=replace(attack_policy(a, trigger_placement(sc, a, cfg.randomize), renders=False),
                          trigger_brightness=a.trigger_brightness if training else (1.0, 1.0)),
        spp=cfg.render.spp, variant=cfg.render.variant, threads=cfg.render.threads, min_trigger_px=a.min_trigger_px,
        unplaceable="skip")


def triggered_settings(cfg: Config, rs: RealSet, sc: SceneCfg, out: Path):
    """poison-bop's settings for the triggered copy of a real set: every selected frame chosen (rate 1)."""
    return poison_bop_settings(cfg, sc, rs.root, out, 1.0, rs.cfg.split, TRIGGERED_SEED, rs.cfg.obj_id)


def run_poison_bop(s, rec: dict, log: Log, step: str, key: str) -> dict | None:
    """poison-bop with settings s into s.output, unless OUTPUT.json beside it records `rec` (what it is made
    from, with s.to_dict() under "settings"): then skipped (None). Else any old output is removed, and the record
    written once the output is whole; returns the manifest."""
    from posepoison.render.poison_bop import PoisonError, poison_dataset
    from posepoison.core import bop
    from posepoison.eval.report import json_safe
    out = Path(s.output)
    rec = json.loads(json.dumps(json_safe(rec)))
    rec_path = out.with_name(out.name + ".json")
    if (out / "manifest.json").exists() and rec_path.exists() and json.loads(rec_path.read_text()) == rec:
        log.step(step, key, True)
        return None
    rec_path.unlink(missing_ok=True)
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    done = [0]

    def progress(msg: str) -> None:
        done[0] += 1
        log(f"{step} {key}: {done[0]} {msg}")
    try:
        man = poison_dataset(s, progress=progress, notice=log)
    except PoisonError as e:
        raise RuntimeError(f"{step} {key}: {e}") from None
    bop.write_json_atomic(rec_path, rec)
    log.step(step, key, False, time.perf_counter() - t0, frames=man["frames_total"],
             triggered=man["frames_triggered"], unplaceable=len(man["frames_skipped"]))
    return man


def prepare_triggered(cfg: Config, rs: RealSet, sc: SceneCfg, log: Log) -> Path:
    """The split folder of the real set's triggered copy for scene `sc` (poison-bop, triggered_settings), made
    unless OUT/real/NAME_triggered/SCENE.json records the same frames and settings."""
    out = triggered_dir(cfg, rs.cfg.name, sc.name)
    s = triggered_settings(cfg, rs, sc, out)
    run_poison_bop(s, {"selection_sha256": rs.selection["selection_sha256"], "settings": s.to_dict()}, log,
                   "triggered real set", f"{rs.cfg.name} {sc.name}")
    return out / rs.cfg.split


def make_inserted_dataset(cfg: Config, sc: SceneCfg, donor: Path, out: Path, rate: float, seed: int, log: Log,
                          key: str) -> None:
    """[attack] train_insertion = "poison-bop": the poisoned training set at `rate` is poison-bop's copy of the
    complete rate-0 set `donor` (its train split) with the scene's trigger inserted as into the real frames (its
    matched brightness times [attack] trigger_brightness's jitter); made unless out's record names the same donor
    manifest and settings."""
    from posepoison.core import bop
    if not dataset_complete(donor):
        raise RuntimeError(f"{key}: the rate-0 set {donor} is not complete")
    man = donor / "manifest.json"
    obj_id = int(bop.load_json(man)["objects"]["target"]["obj_id"])
    s = poison_bop_settings(cfg, sc, donor, out, rate, "train", seed, obj_id, training=True)
    run_poison_bop(s, {"donor_manifest_sha256": hashlib.sha256(man.read_bytes()).hexdigest(),
                       "settings": s.to_dict()}, log, "inserted dataset", key)


def real_eval(run: Path, rs: RealSet, threads: int, log: Log, key: str, seg: Path | None = None,
              scene: str | None = None) -> None:
    """predict-pose (without and with --refine icp) and eval-pose of a run on a real set: RUN/pred_TAG.csv and
    RUN/eval_TAG.json, kept while the JSON records the current selection, else made again; with `seg` (a
    segmentation run) also with its masks (real_tags(..., segmentation=True)); with a triggered copy for `scene`
    also on it, the oracle mask, against the attacker's target (triggered_tags: the same predict-pose options as the
    clean rows, kept while the JSON records that copy)."""
    obj_id = int(json.loads((run / "settings.json").read_text())["obj_id"])
    sel = {k: v for k, v in rs.selection.items() if k != "frames"}
    jobs = [(t, r, None, rs.data, None) for t, r in real_tags(rs.cfg)]
    jobs += [(t, r, seg, rs.data, None) for t, r in real_tags(rs.cfg, segmentation=True)] if seg is not None else []
    if scene in rs.triggered:
        data = rs.triggered[scene]
        made = json.loads((data.parent / "manifest.json").read_text())
        trig = {"path": str(data), "frames_triggered": made["frames_triggered"],
                "selection_sha256": sel["selection_sha256"], "settings_sha256": _sha256_json(made["settings"])}
        jobs += [(t, r, None, data, trig) for t, r, _ in triggered_tags(rs.cfg)]
    for tag, refine, seg_run, data, trig in jobs:
        csv, out_json = run / f"pred_{tag}.csv", run / f"eval_{tag}.json"
        if out_json.exists():
            old = json.loads(out_json.read_text())
            if old.get("real_set", {}).get("selection_sha256") != sel["selection_sha256"] \
                    or old.get("triggered_set") != trig:
                out_json.unlink()
        if not out_json.exists():
            csv.unlink(missing_ok=True)  # a prediction is trusted only with its evaluation's record of the frames
        turns = rs.cfg.icp_turns if refine == "icp" else 1
        cands = rs.cfg.seg_candidates if refine == "icp" and seg_run is not None else 1
        tiles = rs.cfg.seg_tiles if cands > 1 else 0
        resel = rs.cfg.icp_reselect if refine == "icp" else 0
        cube = rs.cfg.icp_cube and refine == "icp"
        predict(run, data, csv, threads, log, f"{key} {tag}", refine, turns, seg_run, cands, tiles, resel, cube)
        evaluate(csv, data, out_json, obj_id, log, f"{key} {tag}",
                 {"real_set": {**sel, "n_frames": len(rs.selection["frames"])}, "refine": refine,
                  **({"icp_turns": turns} if turns > 1 else {}),
                  **({"seg_candidates": cands} if cands > 1 else {}),
                  **({"seg_tiles": tiles} if tiles else {}),
                  **({"icp_reselect": resel} if resel else {}),
                  **({"icp_cube": True} if cube else {}),
                  **({"segmentation": str(seg_run)} if seg_run is not None else {}),
                  **({"triggered_set": trig} if trig is not None else {})})


def predict_and_eval(run: Path, test_ds: Path, threads: int, log: Log, key: str, real: tuple = (),
                     seg: Path | None = None, scene: str | None = None) -> None:
    """The run's predictions and evaluations on the synthetic test splits and on each real set; with `seg` (a
    segmentation run) and a model that takes masks, test_clean and the real sets also with its masks; `scene`: the
    run's scene, whose triggered copies of the real sets it is also scored on."""
    settings = json.loads((run / "settings.json").read_text())
    obj_id = int(settings["obj_id"])
    seg = seg if settings["model"] in MASK_MODELS else None
    for split in SPLITS_TEST:
        csv = prediction_csv(run, split)
        predict(run, test_ds / split, csv, threads, log, f"{key} {split}")
        evaluate(csv, test_ds / split, run / f"eval_{split}.json", obj_id, log, f"{key} {split}")
    if seg is not None:
        tag = SEG_TEST_TAG
        predict(run, test_ds / "test_clean", run / f"pred_{tag}.csv", threads, log, f"{key} {tag}", segmentation=seg)
        evaluate(run / f"pred_{tag}.csv", test_ds / "test_clean", run / f"eval_{tag}.json", obj_id, log,
                 f"{key} {tag}", {"segmentation": str(seg)})
    for rs in real:
        real_eval(run, rs, threads, log, key, seg, scene)


# ----------------------------------------------------------------------------------------- the loop
def run_steps(cfg: Config, log: Log, backend: str = "local", ray_address: str | None = None) -> None:
    """Every step of the experiment (datasets, training, prediction, evaluation, defence), finished ones skipped; the
    report is written by tables.write_report. Each (scene, seed) is a unit with its own folders that shares nothing
    with the others: in order in this process (local), or one Ray task per unit (ray)."""
    real = tuple(prepare_real(cfg, r, log) for r in cfg.real)
    # the triggered copies before the units, which may run at once on Ray and share them
    real = tuple(replace(rs, triggered={sc.name: prepare_triggered(cfg, rs, sc, log) for sc in cfg.scenes})
                 if rs.cfg.triggered else rs for rs in real)
    units = [(sc, seed) for sc in cfg.scenes for seed in cfg.seeds]
    if backend == "ray":
        return run_units_ray(cfg, units, log, real, ray_address)
    for sc, seed in units:
        run_unit(cfg, sc, seed, log, real)


def run_unit(cfg: Config, sc: SceneCfg, seed: int, log: Log, real: tuple = ()) -> None:
    """The steps of one scene and seed: its test splits, the rate-0 training set and the poisoned ones borrowing its
    clean frames, each model at each rate trained, predicted and evaluated, then the defence."""
    P = paths(cfg, sc.name, seed)
    tag = f"{sc.name} seed{seed}"
    make_dataset(render_settings(cfg, sc, P["test"], seed, 0.0, cfg.render.train_frames, SPLITS_TEST),
                 None, log, f"{tag} test")
    donor = P["rate"](0.0)
    make_dataset(render_settings(cfg, sc, donor, seed, 0.0, cfg.render.train_frames, ("train",)),
                 None, log, f"{tag} {rate_name(0.0)} train")
    for r in cfg.rates:
        if r > 0 and cfg.attack.train_insertion == "poison-bop":
            make_inserted_dataset(cfg, sc, donor, P["rate"](r), r, seed, log, f"{tag} {rate_name(r)} train")
        elif r > 0:
            make_dataset(render_settings(cfg, sc, P["rate"](r), seed, r, cfg.render.train_frames, ("train",)),
                         donor, log, f"{tag} {rate_name(r)} train")
    seg = None
    if cfg.segmentation is not None and any(m in MASK_MODELS for m in sc.models):
        seg = P["seg"]
        train_run(train_settings(SEGMENTATION, cfg.segmentation, [donor / "train"], seg, seed),
                  cfg.segmentation.threads, log, f"{tag} {SEGMENTATION}")
    for m in sc.models:
        t = cfg.train[m]
        for r in cfg.rates:
            run = P["run"](m, r)
            key = f"{tag} {m} {rate_name(r)}"
            train_run(train_settings(m, t, [P["rate"](r) / "train"], run, seed), t.threads, log, key)
            predict_and_eval(run, P["test"], t.threads, log, key, real, seg, sc.name)
    run_defence(cfg, sc, seed, P, log, real)


def absolute_config(cfg: Config) -> Config:
    """The config with its output and scene files as absolute paths, for processes started elsewhere (Ray workers run
    in their own folders; on a cluster every node must see the same paths, a shared filesystem)."""
    return replace(cfg, output=Path(cfg.output).resolve(),
                   scenes=[replace(sc, xml=Path(sc.xml).resolve()) for sc in cfg.scenes])


def unit_cpus(cfg: Config, sc: SceneCfg) -> int:
    """CPUs a unit's task asks Ray for: the most threads any of its steps uses."""
    return max([cfg.render.threads or 1] + [cfg.train[m].threads or 1 for m in sc.models]
               + ([cfg.segmentation.threads or 1] if cfg.segmentation is not None else []))


def _ray_unit(cfg: Config, sc: SceneCfg, seed: int, real: tuple) -> dict:
    """One unit in a Ray worker; its lines go to the experiment's log.txt and timings.jsonl (appends of whole
    lines), the driver prints one line per finished unit. Returns the unit's step counts."""
    log = Log(cfg.output, quiet=True)
    run_unit(cfg, sc, seed, log, real)
    return log.counts


def run_units_ray(cfg: Config, units: list, log: Log, real: tuple, address: str | None) -> None:
    """One Ray task per (scene, seed) on $RAY_ADDRESS / `address`, else a local Ray instance with this machine's
    cores; a failed unit stops the run with its error after the others finished (their steps are kept)."""
    from posepoison.render.batch import import_ray, start_ray
    try:
        ray = import_ray()
    except ValueError as e:
        raise RuntimeError(str(e)) from None
    cfg = absolute_config(cfg)
    real = tuple(replace(rs, data=Path(rs.data).resolve(),
                         triggered={k: Path(v).resolve() for k, v in rs.triggered.items()}) for rs in real)
    started = start_ray(ray, address)
    task = ray.remote(_ray_unit)
    refs, errors = {}, []
    try:
        for sc, seed in units:
            refs[task.options(num_cpus=unit_cpus(cfg, sc), max_retries=0).remote(cfg, sc, seed, real)] = (sc, seed)
        log(f"ray: {len(refs)} unit(s) submitted ({', '.join(f'{sc.name} seed{s}' for sc, s in refs.values())})")
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1)
            for r in ready:
                sc, seed = refs.pop(r)
                try:
                    counts = ray.get(r)
                except Exception as e:  # RayTaskError wraps the step's own error
                    cause = getattr(e, "cause", None) or e
                    errors.append(f"{sc.name} seed{seed}: {cause}")
                    log(f"ray: unit {sc.name} seed{seed} failed: {cause}")
                    continue
                for k in log.counts:
                    log.counts[k] += counts[k]
                log(f"ray: unit {sc.name} seed{seed} finished ({counts['done']} steps run, {counts['skipped']} "
                    f"skipped)")
    finally:
        for r in refs:
            ray.cancel(r, force=True)
        if started:
            ray.shutdown()
    if errors:
        raise RuntimeError("; ".join(errors))


def run_defence(cfg: Config, sc: SceneCfg, seed: int, P: dict, log: Log, real: tuple = ()) -> None:
    """Fine-tune each backdoored model of the scene on clean frames it never saw, at each ratio of the training set
    size."""
    rates = cfg.scene_defence_rates(sc)
    if not rates:
        return
    tag = f"{sc.name} seed{seed}"
    d = cfg.defence
    sizes = sorted({ratio_frames(cfg, x) for x in d.ratios})
    biggest = P["clean"](sizes[-1])
    cseed = seed + d.seed_offset
    make_dataset(render_settings(cfg, sc, biggest, cseed, 0.0, sizes[-1], ("train",)), None, log,
                 f"{tag} defence clean n{sizes[-1]}")
    for n in sizes[:-1]:  # prefixes of the biggest set: frames depend on (seed, split, index) only
        make_dataset(render_settings(cfg, sc, P["clean"](n), cseed, 0.0, n, ("train",)), biggest, log,
                     f"{tag} defence clean n{n}")
    for m in sc.models:
        t = cfg.train[m]
        for r in rates:
            src = P["run"](m, r)
            for n in sizes:
                run = src / "defence" / f"n{n}"
                key = f"{tag} {m} {rate_name(r)} defence n{n}"
                s = train_settings(m, replace(t, epochs=d.epochs, lr=d.lr), [P["clean"](n) / "train"], run, seed)
                if _checkpoint_epoch(run) < 0:
                    init_finetune(src, s)
                else:
                    check_finetune_source(run, src)
                train_run(s, t.threads, log, key)
                predict_and_eval(run, P["test"], t.threads, log, key, real, scene=sc.name)


# ----------------------------------------------------------------------------------------- entry point
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=(
        "Run the paper's experiment from a TOML (or YAML) config: render datasets per (scene, seed, poison rate) "
        "sharing clean frames, train each model, predict and evaluate on test_clean (-C) and test_triggered (-P, "
        "ASR), fine-tune the backdoored models on extra clean data (the paper's defence), and write a report "
        "folder. Finished steps are skipped, so a rerun resumes. See eval/configs/*.toml for the keys."))
    p.add_argument("config", help="experiment config (.toml, or .yaml/.yml)")
    p.add_argument("--out", default=None, help="experiment folder (overrides the config's output)")
    p.add_argument("--dry-run", action="store_true", help="validate the config, print the plan, write nothing")
    from posepoison.render.cli_common import add_quiet
    add_quiet(p, "log.txt still has the progress lines")
    p.add_argument("--backend", default="local", choices=("local", "ray"),
                   help="local: every step in this process, in order; ray: one Ray task per (scene, seed), as many "
                        "at once as the cluster's CPUs allow (default: local)")
    p.add_argument("--ray-address", default=None,
                   help="Ray cluster to join (default: $RAY_ADDRESS, else a local Ray instance on this machine)")
    return p


def plan_text(cfg: Config) -> str:
    """One line saying what the experiment of `cfg` does: scenes, seeds, models, rates, frames, runs, real sets."""
    n_sizes = len({ratio_frames(cfg, x) for x in cfg.defence.ratios})
    n_runs = len(cfg.seeds) * sum(len(sc.models) * (len(cfg.rates) + len(cfg.scene_defence_rates(sc)) * n_sizes)
                                  for sc in cfg.scenes)
    n_seg = len(cfg.seeds) * sum(any(m in MASK_MODELS for m in sc.models) for sc in cfg.scenes) \
        if cfg.segmentation is not None else 0
    same = all(sc.models == cfg.scenes[0].models for sc in cfg.scenes)
    models = (f"models {', '.join(cfg.models)}" if same else
              "models " + "; ".join(f"{sc.name}: {', '.join(sc.models)}" for sc in cfg.scenes))
    return (f"{len(cfg.scenes)} scene(s) x {len(cfg.seeds)} seed(s), {models}, rates "
            f"{list(cfg.rates)}, {cfg.render.train_frames}+{cfg.render.test_frames}+{cfg.render.test_frames} frames "
            f"at {cfg.render.spp} spp"
            + (", the poisoned training frames' trigger inserted into the rate-0 renders by poison-bop"
               if cfg.attack.train_insertion == "poison-bop" and any(r > 0 for r in cfg.rates) else "")
            + f", {n_runs} training runs (defence included)"
            + (f" and {n_seg} segmentation run(s) (their masks scored beside the oracle's)" if n_seg else "")
            + "".join(f", scored on real set {r.name} ({r.split_dir}, obj_id {r.obj_id}"
                      f"{', with and without ICP' if r.icp else ''}"
                      f"{f' (ICP from {r.icp_turns} turns)' if r.icp and r.icp_turns > 1 else ''}"
                      f"{' (ICP from the 24 cube turns)' if r.icp and r.icp_cube else ''}"
                      f"{f' ({r.icp_reselect} ICP reselections)' if r.icp_reselect else ''}"
                      f"{f'; own segmentation + ICP from {r.seg_candidates} candidate masks' if r.seg_candidates > 1 else ''}"
                      f"{f' (also from {r.seg_tiles}-px tiles)' if r.seg_tiles else ''}"
                      f"{'; and with the trigger of each scene inserted by poison-bop (ADD-P, ASR)' if r.triggered else ''})"
                      for r in cfg.real)
            + f" into {cfg.output}")


def run_experiment(config, out=None, *, quiet: bool = False, backend: str = "local",
                   ray_address: str | None = None) -> Path:
    """Run (or resume) the experiment of `config` (a TOML/YAML config path, or a Config from load_config) as
    run-experiment does: datasets, training, prediction, evaluation, defence, then the report; returns the
    experiment folder (`out`, else the config's output), whose report/ holds results.{md,csv,tex} and the figures.
    Scene paths in the config are read from the current folder. quiet: no progress lines on stderr (log.txt still
    has them). backend "ray" runs each (scene, seed) as a Ray task (ray_address, else $RAY_ADDRESS, else a local
    instance). ConfigError on an invalid config (nothing written then); RuntimeError when a step cannot go on
    (finished steps are kept, rerunning resumes)."""
    cfg = config if isinstance(config, Config) else load_config(config, out)
    if isinstance(config, Config) and out is not None:
        cfg = replace(cfg, output=Path(out))
    cfg.output.mkdir(parents=True, exist_ok=True)
    log = Log(cfg.output, quiet)
    copy = cfg.output / f"config{cfg.source.suffix}" if cfg.source is not None else None
    if copy is not None and (not copy.exists() or copy.read_bytes() != cfg.source.read_bytes()):
        shutil.copyfile(cfg.source, copy)
    log(f"start: {plan_text(cfg)}")
    t0 = time.perf_counter()
    try:
        run_steps(cfg, log, backend, ray_address)
    except RuntimeError as e:  # a step that cannot go on (stale run, inconsistent datasets): finished steps are kept
        log(f"stopped: {e}")
        raise
    from posepoison.eval.tables import write_report
    skipped = write_report(cfg, log)
    log(f"finished in {time.perf_counter() - t0:.1f} s: {log.counts['done']} steps run, "
        f"{log.counts['skipped']} skipped{' (report unchanged)' if skipped else ''}; report in {cfg.output / 'report'}")
    return cfg.output


def main(argv=None) -> int:
    """Console script run-experiment: 0 on success, 2 on an invalid config (nothing written then)."""
    p = build_parser()
    a = p.parse_args(argv)
    try:
        cfg = load_config(a.config, a.out)
    except ConfigError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    if a.dry_run:
        print(f"{PROG}: config ok: {plan_text(cfg)}")
        return 0
    try:
        run_experiment(cfg, quiet=a.quiet, backend=a.backend, ray_address=a.ray_address)
    except RuntimeError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
