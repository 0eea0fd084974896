"""run-experiment's config: the TOML (or YAML) file parsed and validated into a Config, with the defaults.

Every key is checked before anything is written: ConfigError names the key and what is allowed. Scene and [real]
paths are read from the current folder; [randomize] holds render-poison's options with _ for -. A [[scenes]] table
may hold its own `models` (overriding the top-level list for that scene: one config trains each of the paper's
setups with its own network) and `defence = false` (that scene's models are not fine-tuned).
"""
from __future__ import annotations

import math
import os
import re
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path

from posepoison.attack.offset import AttackOffset
from posepoison.models import MASK_MODELS, MODELS, SEGMENTATION
from posepoison.core.units import mm_to_m

DEFAULT_RATES = (0.0, 0.05, 0.10, 0.15, 0.20)
DEFAULT_RATIOS = (0.1, 0.25, 0.5, 1.0)


class ConfigError(ValueError):
    """The config is invalid; the message names the key and what is allowed."""


@dataclass
class SceneCfg:
    name: str
    xml: Path
    defines: dict = field(default_factory=dict)
    models: tuple = ()                 # the models trained on this scene: its own `models`, else the top-level list
    defence: bool = True               # fine-tune this scene's backdoored models (when [defence] is enabled)


@dataclass
class RenderCfg:
    train_frames: int = 200
    test_frames: int = 50
    spp: int = 16
    size: tuple | None = None          # (W, H); None: the scene's film (K scaled with it)
    variant: str | None = None
    threads: int | None = None
    frames_per_shard: int = 1000


@dataclass
class AttackCfg:
    offset_t_mm: tuple = AttackOffset.t_mm     # the offset's defaults are AttackOffset's
    offset_rot_deg: tuple = AttackOffset.rot_deg
    offset_rot_kind: str = AttackOffset.rot_kind
    offset_frame: str = AttackOffset.frame
    trigger_policy: str | None = None  # None: the scene's trigger_policy parameter, else table
    min_trigger_visib: float = 0.3
    max_target_hidden: float = 0.5
    min_trigger_px: int = 150
    table_max_gap_mm: float = 50.0
    table_side: str = "any"
    min_visib: float = 0.6
    trigger_composite: str = "physical"  # or "paste": render-poison --trigger-composite
    # --trigger-brightness MIN:MAX of the poisoned training frames (render-poison's; poison-bop's with
    # train_insertion, times the matched brightness); never a real triggered test copy's
    trigger_brightness: tuple = (1.0, 1.0)
    train_insertion: str = "render"    # or "poison-bop": the poisoned training frames' trigger (INSERTIONS)


@dataclass
class TrainCfg:
    epochs: int = 5
    batch_size: int = 8
    lr: float = 1e-3
    crop_size: int = 128
    crop_scale: float | None = None    # crop side / object bbox side; None: train-pose's default
    precision: str | None = None       # "fp32", "bf16" or "auto"; None: train-pose's default ("auto")
    refine_iters: int | None = None    # DenseFusion's learnt refiner; None: train-pose's default (2)
    ema: float | None = None           # train-pose --ema (per-step decay of the weights' average); None: off
    width: int = 32
    n_points: int = 500
    val_fraction: float = 0.1
    augment: bool = True
    workers: int = 0
    threads: int = 1


@dataclass
class DefenceCfg:
    enabled: bool = True
    ratios: tuple = DEFAULT_RATIOS     # clean frames = ratio x train_frames
    rates: tuple | None = None         # backdoored models to fine-tune; None: the largest rate > 0
    epochs: int = 1
    lr: float = 1e-4
    seed_offset: int = 1000            # clean data rendered with seed + seed_offset: frames never seen


@dataclass
class RealCfg:
    """A BOP split every trained model is scored on beside the synthetic test splits (real photographs, say)."""
    name: str
    path: Path                         # the BOP dataset folder (models/ and the split folder inside it)
    split: str                         # split folder name, e.g. "test"
    obj_id: int                        # the object scored: the scenes' target
    max_frames: int | None = None      # after stride: the first max_frames frames
    stride: int = 1                    # every stride-th labelled frame, in (scene, image) order
    icp: bool = True                   # also score predict-pose --refine icp
    icp_turns: int = 1                 # its --icp-turns (ICP also started from the estimate turned about model z)
    seg_candidates: int = 1            # with a learnt segmentation, its ICP rows' --seg-candidates
    seg_tiles: int = 0                 # and their --seg-tiles (candidates also from a tiled coarse pass; px, 0: off)
    icp_reselect: int = 0              # the ICP rows' --icp-reselect (ICP rounds on the points the pose explains)
    icp_cube: bool = False             # the ICP rows' --icp-cube (ICP from the 24 cube turns of the estimate)
    triggered: bool = False            # also a copy with each scene's trigger inserted by poison-bop (every
                                       # frame, the [attack] offset): ADD-P and ASR on real photographs

    @property
    def split_dir(self) -> Path:
        return self.path / self.split


@dataclass
class Config:
    output: Path
    scenes: list
    models: tuple                      # every model some scene trains, in first-use order
    rates: tuple
    seeds: tuple
    render: RenderCfg
    attack: AttackCfg
    train: dict                        # model -> TrainCfg
    defence: DefenceCfg
    figure_frame: int = 0
    source: Path | None = None
    randomize: dict = field(default_factory=dict)  # render-poison option name -> value as its text option holds it
    real: tuple = ()                   # RealCfg
    segmentation: "TrainCfg | None" = None  # [train.segmentation]: a learnt mask per (scene, seed), else None

    def defence_rates(self) -> tuple:
        if not self.defence.enabled:
            return ()
        if self.defence.rates is not None:
            return self.defence.rates
        pos = [r for r in self.rates if r > 0]
        return (max(pos),) if pos else ()

    def scene_defence_rates(self, scene: SceneCfg) -> tuple:
        """defence_rates() for a scene whose models are fine-tuned, () for one with defence = false."""
        return self.defence_rates() if scene.defence else ()


def _check_keys(d: dict, allowed, where: str):
    unknown = sorted(set(d) - set(allowed))
    if unknown:
        raise ConfigError(f"unknown key(s) {', '.join(map(repr, unknown))} in {where}; allowed: {', '.join(sorted(allowed))}")


def _fields(cls) -> list:
    return list(cls.__dataclass_fields__)


def _num(v, where: str, kind=float, lo=None, hi=None, lo_open=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (kind is int and not isinstance(v, int)):
        raise ConfigError(f"{where} must be {'an integer' if kind is int else 'a number'}, got {v!r}")
    if isinstance(v, float) and not math.isfinite(v):
        raise ConfigError(f"{where} must be finite, got {v!r}")
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise ConfigError(f"{where} must be {'>' if lo_open else '>='} {lo}, got {v!r}")
    if hi is not None and v > hi:
        raise ConfigError(f"{where} must be <= {hi}, got {v!r}")
    return kind(v)


def _list(v, where: str, n=None) -> list:
    if not isinstance(v, (list, tuple)) or (n is not None and len(v) != n) or (n is None and not v):
        raise ConfigError(f"{where} must be a {'list of ' + str(n) if n else 'non-empty list'}, got {v!r}")
    return list(v)


def _models(v, where: str) -> tuple:
    """A non-empty list of known, distinct model names as a tuple; ConfigError naming `where` otherwise."""
    models = tuple(_list(v, where))
    bad = [m for m in models if m not in MODELS]
    if bad or len(set(models)) != len(models):
        raise ConfigError(f"unknown or repeated model(s) {bad or models} in {where}; choose from {', '.join(MODELS)}")
    return models


def _section(raw: dict, name: str, cls, where: str, base=None):
    d = raw.get(name, {})
    if not isinstance(d, dict):
        raise ConfigError(f"[{where}] must be a table, got {d!r}")
    _check_keys(d, _fields(cls), f"[{where}]")
    return replace(base if base is not None else cls(), **d), d


def _validate_render(r: RenderCfg) -> RenderCfg:
    r.train_frames = _num(r.train_frames, "render.train_frames", int, 1)
    r.test_frames = _num(r.test_frames, "render.test_frames", int, 1)
    r.spp = _num(r.spp, "render.spp", int, 1)
    r.frames_per_shard = _num(r.frames_per_shard, "render.frames_per_shard", int, 1)
    if r.size is not None:
        r.size = tuple(_num(x, "render.size", int, 8) for x in _list(r.size, "render.size", 2))
    if r.threads is not None:
        r.threads = _num(r.threads, "render.threads", int, 1)
    return r


# How the trigger enters the poisoned training sets: rendered into the scene by render-poison, or inserted by
# poison-bop into the rate-0 set's renders (as into a triggered real set), so that training sees the same inserter
# as the real test frames. The synthetic test_triggered split is rendered either way.
INSERTIONS = ("render", "poison-bop")


def _validate_attack(a: AttackCfg) -> AttackCfg:
    from posepoison.attack.placement import PlacementPolicy
    a.offset_t_mm = tuple(_num(x, "attack.offset_t_mm") for x in _list(a.offset_t_mm, "attack.offset_t_mm", 3))
    a.offset_rot_deg = tuple(_num(x, "attack.offset_rot_deg") for x in _list(a.offset_rot_deg, "attack.offset_rot_deg", 3))
    for k in ("min_trigger_visib", "max_target_hidden", "min_visib"):
        setattr(a, k, _num(getattr(a, k), f"attack.{k}", float, 0, 1))
    a.min_trigger_px = _num(a.min_trigger_px, "attack.min_trigger_px", int, 0)
    from posepoison.render.paste import COMPOSITES, check_composite_fits
    if a.trigger_composite not in COMPOSITES:
        raise ConfigError(f"[attack]: trigger_composite must be one of {', '.join(COMPOSITES)}, "
                          f"got {a.trigger_composite!r}")
    if a.train_insertion not in INSERTIONS:
        raise ConfigError(f"[attack]: train_insertion must be one of {', '.join(INSERTIONS)}, "
                          f"got {a.train_insertion!r}")
    a.trigger_brightness = tuple(_num(x, "attack.trigger_brightness", float)
                                 for x in _list(a.trigger_brightness, "attack.trigger_brightness", 2))
    try:
        AttackOffset(a.offset_t_mm, a.offset_rot_deg, a.offset_rot_kind, a.offset_frame)
        a.table_max_gap_mm = _num(a.table_max_gap_mm, "attack.table_max_gap_mm", float, 0)
        pol = PlacementPolicy(policy=a.trigger_policy or "table", table_max_gap_m=float(mm_to_m(a.table_max_gap_mm)),
                              table_side=a.table_side, trigger_brightness=a.trigger_brightness)
        check_composite_fits(a.trigger_composite, pol)
    except ValueError as e:
        raise ConfigError(f"[attack]: {e}") from None
    return a


def _validate_train(t: TrainCfg, where: str) -> TrainCfg:
    for k in ("epochs", "batch_size", "width", "n_points", "threads"):
        setattr(t, k, _num(getattr(t, k), f"{where}.{k}", int, 1))
    t.workers = _num(t.workers, f"{where}.workers", int, 0)
    t.crop_size = _num(t.crop_size, f"{where}.crop_size", int, 32)
    if t.crop_size % 8:
        raise ConfigError(f"{where}.crop_size must be a multiple of 8, got {t.crop_size}")
    if t.crop_scale is not None:
        t.crop_scale = _num(t.crop_scale, f"{where}.crop_scale", float, 1, 4)
    if t.refine_iters is not None:
        t.refine_iters = _num(t.refine_iters, f"{where}.refine_iters", int, 0, 8)
    if t.ema is not None:
        t.ema = _num(t.ema, f"{where}.ema", float, 0)
        if t.ema >= 1:
            raise ConfigError(f"{where}.ema must be in [0, 1) (a per-step decay such as 0.998), got {t.ema}")
    if t.precision is not None:
        from posepoison.models.train import PRECISIONS
        if t.precision not in PRECISIONS:
            raise ConfigError(f"{where}.precision must be one of {', '.join(map(repr, PRECISIONS))}, got {t.precision!r}")
    t.lr = _num(t.lr, f"{where}.lr", float, 0, lo_open=True)
    t.val_fraction = _num(t.val_fraction, f"{where}.val_fraction", float, 0)
    if t.val_fraction >= 1:
        raise ConfigError(f"{where}.val_fraction must be in [0, 1), got {t.val_fraction}")
    return t


# [randomize]: render-poison's domain randomisation, sensor and view options, named as its flags with _ for -
RANDOMIZE_FLAGS = ("textures", "annotate_distractors", "physics", "jitter_object_colors", "depth_noise", "rgb_degrade")


RANDOMIZE_PATHS = ("texture_dir", "distractor_dir", "envmap")


RANDOMIZE_RANGES = ("distractors", "area_lights", "env_intensity", "view_distance_m", "view_elevation_deg",
                    "view_inplane_deg")


RANDOMIZE_NUMBERS = ("view_lookat_jitter_m", "upright_fraction", "distractor_radius_m")
RANDOMIZE_KEYS = RANDOMIZE_FLAGS + RANDOMIZE_PATHS + RANDOMIZE_RANGES + RANDOMIZE_NUMBERS + ("up_model",)


def _parse_randomize(d) -> dict:
    """[randomize] as the values render-poison's parsed options hold (flags bool, ranges "A:B", up_model "x,y,z")."""
    if not isinstance(d, dict):
        raise ConfigError(f"[randomize] must be a table of render-poison options, got {d!r}")
    _check_keys(d, RANDOMIZE_KEYS, "[randomize]")
    out = {}
    for k, v in d.items():
        where = f"randomize.{k}"
        if k in RANDOMIZE_FLAGS:
            if not isinstance(v, bool):
                raise ConfigError(f"{where} must be true or false, got {v!r}")
        elif k in RANDOMIZE_PATHS:
            if not isinstance(v, str) or not v:
                raise ConfigError(f"{where} must be a path (relative to the current folder {Path.cwd()})"
                                  + (" or 'sky' / 'studio'" if k == "envmap" else "") + f", got {v!r}")
        elif k in RANDOMIZE_NUMBERS:
            v = _num(v, where)
        else:  # a range "A:B" or [A, B]; up_model "x,y,z" or [x, y, z]
            n, sep = (3, ",") if k == "up_model" else (2, ":")
            if isinstance(v, (list, tuple)):
                for x in _list(v, where, n):
                    _num(x, where)
                v = sep.join(map(str, v))  # as written: an integer range stays integers
            elif not isinstance(v, str):
                raise ConfigError(f"{where} must be \"{sep.join('ABC'[:n])}\" or a list of {n} numbers, got {v!r}")
        out[k] = v
    return out


def scene_render_settings(scene: SceneCfg, randomize: dict):
    """render-poison's RenderSettings for the scene at its defaults plus the [randomize] options: views and poses
    come from the scene's <default>s and randomisation from the options exactly as on render-poison's command line.
    ValueError, FileNotFoundError or SceneError naming the option on bad values."""
    from posepoison.render.cli import settings_from_options
    return settings_from_options(scene.xml, **{**randomize, "defines": dict(scene.defines)})


def _check_randomize(scene: SceneCfg, randomize: dict, where: str) -> None:
    from posepoison.render.dataset_job import validate_settings
    from posepoison.render.randomize import find_meshes
    from posepoison.render.scene_spec import SceneError
    try:
        s = scene_render_settings(scene, randomize)
        validate_settings(s)
        if s.randomization.distractors[1] > 0:
            find_meshes(s.randomization.distractor_dir)
    except (ValueError, FileNotFoundError, SceneError, ImportError) as e:
        raise ConfigError(f"[randomize] with {where}: {e} (keys are render-poison's options with _ for -; paths are "
                          f"read from the current folder {Path.cwd()})") from None


def real_frames(r: RealCfg, where: str) -> list:
    """[(scene folder, im_id)] of the split's frames that label r.obj_id, in (scene, image) order, after stride and
    max_frames; ConfigError naming the key when the folder, the split, its labels or the model are missing."""
    from posepoison.core import bop
    if not r.path.is_dir():
        raise ConfigError(f"{where}.path: BOP folder {r.path} does not exist (relative paths are read from the "
                          f"current folder {Path.cwd()})")
    scene_dirs = bop.find_scene_dirs(r.split_dir) if r.split_dir.is_dir() else []
    if not scene_dirs:
        held = sorted(p.name for p in r.path.iterdir() if p.is_dir() and p.name != "models")
        raise ConfigError(f"{where}.split: {r.split_dir} holds no BOP scene folder (no scene_gt.json at or below "
                          f"it); split folders in {r.path}: {', '.join(held) or 'none'}")
    try:
        info = bop.read_models_info(bop.find_models_dir(scene_dirs[0]))
    except (FileNotFoundError, ValueError) as e:
        raise ConfigError(f"{where}.path: {e}; the dataset needs models/models_info.json with the object") from None
    if r.obj_id not in info:
        raise ConfigError(f"{where}.obj_id {r.obj_id} has no model in {r.path / 'models'} (models_info.json lists "
                          f"{sorted(info)})")
    frames, labelled, not_first = [], set(), 0
    for sd in scene_dirs:
        try:
            gt = bop.read_scene_gt(sd)
        except (ValueError, KeyError, TypeError) as e:
            raise ConfigError(f"{where}.split: {sd / 'scene_gt.json'} is unreadable ({e})") from None
        for im_id in sorted(gt):
            ids = [g.obj_id for g in gt[im_id]]
            labelled.update(ids)
            if r.obj_id in ids:
                frames.append((sd, im_id))
                not_first += ids[0] != r.obj_id
    if not frames:
        raise ConfigError(f"{where}.obj_id {r.obj_id} is not labelled in any frame of {r.split_dir} (its "
                          f"scene_gt.json labels obj_id {sorted(labelled)})")
    if not_first:
        raise ConfigError(f"{where}.obj_id {r.obj_id} is not the first object of scene_gt.json in {not_first} "
                          f"frame(s) of {r.split_dir}; predict-pose reads the mask of gt index 0, so use a split "
                          "whose frames list the object first")
    frames = frames[::r.stride]
    return frames[:r.max_frames] if r.max_frames is not None else frames


REAL_KEYS = ("name", "path", "split", "obj_id", "max_frames", "stride", "icp", "icp_turns", "seg_candidates",
             "seg_tiles", "icp_reselect", "icp_cube", "triggered")


def _parse_real(v, scenes: list, segmentation: bool = False) -> tuple:
    """[real] (one table) or [[real]] (a list of them) as RealCfg, each checked against its BOP folder;
    segmentation: whether the config trains a learnt segmentation (seg_candidates needs one)."""
    from posepoison.render.scene_spec import load_scene_spec
    entries = [v] if isinstance(v, dict) else v
    if not isinstance(entries, list):
        raise ConfigError(f"[real] must be a table or a list of tables ([[real]]), got {v!r}")
    targets = {sc.name: load_scene_spec(sc.xml, sc.defines).target.obj_id for sc in scenes} if entries else {}
    out = []
    for k, d in enumerate(entries):
        where = f"real[{k}]"
        if not isinstance(d, dict):
            raise ConfigError(f"{where} must be a table with name, path, split, obj_id")
        _check_keys(d, REAL_KEYS, where)
        for key in ("name", "path", "split", "obj_id"):
            if key not in d:
                raise ConfigError(f"{where}.{key} is required (name, path, split, obj_id; optional max_frames, "
                                  "stride, icp, icp_turns, icp_cube, icp_reselect, seg_candidates, seg_tiles, "
                                  "triggered)")
        name = d["name"]
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", name) \
                or name in [r.name for r in out]:
            raise ConfigError(f"{where}.name {name!r} must be unique, of letters, digits, _ . - (it names files)")
        for key in ("path", "split"):
            if not isinstance(d[key], str) or not d[key]:
                raise ConfigError(f"{where}.{key} must be a non-empty string, got {d[key]!r}")
        for key in ("icp", "icp_cube", "triggered"):
            if key in d and not isinstance(d[key], bool):
                raise ConfigError(f"{where}.{key} must be true or false, got {d[key]!r}")
        r = RealCfg(name, Path(d["path"]), d["split"], _num(d["obj_id"], f"{where}.obj_id", int, 1),
                    None if d.get("max_frames") is None else _num(d["max_frames"], f"{where}.max_frames", int, 1),
                    _num(d.get("stride", 1), f"{where}.stride", int, 1), d.get("icp", True),
                    _num(d.get("icp_turns", 1), f"{where}.icp_turns", int, 1),
                    _num(d.get("seg_candidates", 1), f"{where}.seg_candidates", int, 1),
                    _num(d.get("seg_tiles", 0), f"{where}.seg_tiles", int, 0),
                    _num(d.get("icp_reselect", 0), f"{where}.icp_reselect", int, 0), d.get("icp_cube", False),
                    d.get("triggered", False))
        if r.icp_turns > 1 and not r.icp:
            raise ConfigError(f"{where}.icp_turns {r.icp_turns} sets where ICP starts; set icp = true or drop it")
        if r.icp_cube and not r.icp:
            raise ConfigError(f"{where}.icp_cube sets where ICP starts; set icp = true or drop it")
        if r.icp_cube and r.icp_turns > 1:
            raise ConfigError(f"{where}.icp_cube starts ICP from every quarter turn about x, y and z already; drop "
                              f"icp_turns {r.icp_turns}")
        if r.icp_reselect and not r.icp:
            raise ConfigError(f"{where}.icp_reselect {r.icp_reselect} adds ICP rounds; set icp = true or drop it")
        if r.seg_candidates > 1 and not r.icp:
            raise ConfigError(f"{where}.seg_candidates {r.seg_candidates} picks among learnt masks by the depth "
                              "their ICP poses explain; set icp = true or drop it")
        if r.seg_candidates > 1 and not segmentation:
            raise ConfigError(f"{where}.seg_candidates {r.seg_candidates} picks among a learnt segmentation's "
                              "masks; add a [train.segmentation] table or drop it")
        from posepoison.models.infer import MIN_TILE_PX
        if r.seg_tiles and (r.seg_candidates < 2 or r.seg_tiles < MIN_TILE_PX):
            raise ConfigError(f"{where}.seg_tiles {r.seg_tiles} is a tile side in pixels (>= {MIN_TILE_PX}) whose "
                              "coarse pass adds candidates; it needs seg_candidates >= 2")
        other = {n: o for n, o in targets.items() if o != r.obj_id}
        if other:
            raise ConfigError(f"{where}.obj_id {r.obj_id} is not the target the models learn (scene(s) "
                              + ", ".join(f"{n}: target_obj_id {o}" for n, o in other.items())
                              + "); set the real set's obj_id, or target_obj_id in the scene's defines")
        real_frames(r, where)
        out.append(r)
    return tuple(out)


def trigger_placement(scene: SceneCfg, attack: AttackCfg, randomize: dict) -> str:
    """The trigger policy a scene's datasets are rendered with: [attack] trigger_policy, else the scene's own."""
    return attack.trigger_policy or scene_render_settings(scene, randomize).trigger_policy.policy


def _check_triggered(real: tuple, scenes: list) -> None:
    """A triggered real set inserts each scene's trigger: every scene needs one."""
    from posepoison.render.scene_spec import load_scene_spec
    for k, r in enumerate(real):
        for sc in scenes if r.triggered else ():
            if load_scene_spec(sc.xml, sc.defines).trigger is None:
                raise ConfigError(f"real[{k}].triggered inserts each scene's trigger into the real frames, but "
                                  f"{sc.xml} has no shape with id=\"trigger\"; give the scene a trigger or drop "
                                  "triggered")


TOP_KEYS = ("output", "scenes", "models", "rates", "seeds", "render", "randomize", "attack", "train", "defence",
            "report", "real")


def parse_config(raw: dict, source: Path | None = None, out_override=None) -> Config:
    """A validated Config from the parsed TOML/YAML table; raises ConfigError naming the first problem."""
    from posepoison.render.scene_spec import SceneError, load_scene_spec, parse_define
    if not isinstance(raw, dict):
        raise ConfigError("the config must be a table of keys")
    _check_keys(raw, TOP_KEYS, "the top level")
    output = out_override if out_override is not None else raw.get("output")
    if not output or not isinstance(output, (str, os.PathLike)):
        raise ConfigError("output (the experiment folder) is required: output = \"out/experiments/NAME\" or --out DIR")
    top_models = _models(raw.get("models", ["densefusion"]), "models")
    rates = tuple(_num(r, "rates", float) for r in _list(raw.get("rates", list(DEFAULT_RATES)), "rates"))
    for r in rates:
        if not 0 <= r <= 1:
            raise ConfigError(f"poison rate {r} in rates is outside [0, 1]")
    if len(set(rates)) != len(rates):
        raise ConfigError(f"rates {list(rates)} repeat a rate")
    rates = tuple(sorted(rates))
    seeds = tuple(_num(s, "seeds", int, 0) for s in _list(raw.get("seeds", [0]), "seeds"))
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"seeds {list(seeds)} repeat a seed")

    scenes_raw = _list(raw.get("scenes", [{"xml": "scenes/ycb_banana.xml"}]), "scenes")
    scenes = []
    for k, sc in enumerate(scenes_raw):
        where = f"scenes[{k}]"
        if not isinstance(sc, dict):
            raise ConfigError(f"{where} must be a table with xml (and optionally name, defines)")
        _check_keys(sc, ("name", "xml", "defines", "models", "defence"), where)
        if "xml" not in sc:
            raise ConfigError(f"{where}.xml (the scene XML path) is required")
        xml = Path(sc["xml"])
        if not xml.is_file():
            raise ConfigError(f"{where}.xml: scene file {xml} does not exist (relative paths are read from the "
                              f"current folder {Path.cwd()})")
        defines = sc.get("defines", {})
        if isinstance(defines, list):  # "-D" style: ["name=value", ...]
            try:
                defines = dict(parse_define(d) for d in defines)
            except (ValueError, SceneError) as e:
                raise ConfigError(f"{where}.defines: {e}") from None
        if not isinstance(defines, dict):
            raise ConfigError(f"{where}.defines must be a table name = value or a list of \"name=value\"")
        defines = {str(a): str(b) for a, b in defines.items()}
        try:
            spec = load_scene_spec(xml, defines)
        except (SceneError, FileNotFoundError, ValueError) as e:
            raise ConfigError(f"{where}: {e}") from None
        if spec.trigger is None and any(r > 0 for r in rates):
            raise ConfigError(f"{where}: {xml} has no shape with id=\"trigger\", so rates > 0 are impossible")
        name = str(sc.get("name", xml.stem))
        if not name or any(c in name for c in "/\\ ") or name in [s.name for s in scenes]:
            raise ConfigError(f"{where}.name {name!r} must be unique and hold no spaces or slashes")
        sc_models = _models(sc["models"], f"{where}.models") if "models" in sc else top_models
        if not isinstance(sc.get("defence", True), bool):
            raise ConfigError(f"{where}.defence must be true or false, got {sc['defence']!r}")
        scenes.append(SceneCfg(name, xml, defines, sc_models, sc.get("defence", True)))
    models = tuple(dict.fromkeys(m for sc in scenes for m in sc.models))

    render, _ = _section(raw, "render", RenderCfg, "render")
    render = _validate_render(render)
    attack, _ = _section(raw, "attack", AttackCfg, "attack")
    attack = _validate_attack(attack)

    train_raw = raw.get("train", {})
    if not isinstance(train_raw, dict):
        raise ConfigError("[train] must be a table")
    _check_keys(train_raw, _fields(TrainCfg) + list(MODELS) + [SEGMENTATION], "[train]")
    common = replace(TrainCfg(), **{k: v for k, v in train_raw.items() if k not in MODELS + (SEGMENTATION,)})
    train = {}
    for m in models:
        per = train_raw.get(m, {})
        if not isinstance(per, dict):
            raise ConfigError(f"[train.{m}] must be a table")
        _check_keys(per, _fields(TrainCfg), f"[train.{m}]")
        train[m] = _validate_train(replace(common, **per), f"train.{m}" if per else "train")
    segmentation = _parse_segmentation(train_raw, common, scenes)

    defence, dd = _section(raw, "defence", DefenceCfg, "defence")
    if not isinstance(defence.enabled, bool):
        raise ConfigError(f"defence.enabled must be true or false, got {defence.enabled!r}")
    defence.ratios = tuple(_num(x, "defence.ratios", float, 0, lo_open=True) for x in _list(defence.ratios, "defence.ratios"))
    defence.ratios = tuple(sorted(set(defence.ratios)))
    defence.epochs = _num(defence.epochs, "defence.epochs", int, 1)
    defence.lr = _num(defence.lr, "defence.lr", float, 0, lo_open=True)
    defence.seed_offset = _num(defence.seed_offset, "defence.seed_offset", int, 1)
    if defence.rates is not None:
        defence.rates = tuple(_num(r, "defence.rates", float) for r in _list(defence.rates, "defence.rates"))
        missing = [r for r in defence.rates if r not in rates or r == 0]
        if missing:
            raise ConfigError(f"defence.rates {missing} must be rates > 0 listed in rates {list(rates)}")
    if defence.enabled and defence.rates is None and not any(r > 0 for r in rates):
        raise ConfigError("the defence fine-tunes a backdoored model: add a rate > 0 to rates or set defence.enabled = false")

    rep = raw.get("report", {})
    if not isinstance(rep, dict):
        raise ConfigError("[report] must be a table")
    _check_keys(rep, ("figure_frame",), "[report]")
    fig = _num(rep.get("figure_frame", 0), "report.figure_frame", int, 0)
    if fig >= render.test_frames:
        raise ConfigError(f"report.figure_frame {fig} must be < render.test_frames {render.test_frames}")
    randomize = _parse_randomize(raw.get("randomize", {}))
    for k, sc in enumerate(scenes):
        _check_randomize(sc, randomize, f"scenes[{k}] ({sc.xml})")
    real = _parse_real(raw.get("real", []), scenes, segmentation is not None)
    _check_triggered(real, scenes)
    return Config(Path(output), scenes, models, rates, seeds, render, attack, train, defence, fig, source,
                  randomize, real, segmentation)


def _parse_segmentation(train_raw: dict, common: TrainCfg, scenes: list) -> TrainCfg | None:
    """[train.segmentation] (TrainCfg keys over [train]'s) as a TrainCfg, None without the table; ConfigError when
    no scene trains a model that takes a mask (DenseFusion- and PoseDiffusion-style)."""
    if SEGMENTATION not in train_raw:
        return None
    per = train_raw[SEGMENTATION]
    if not isinstance(per, dict):
        raise ConfigError(f"[train.{SEGMENTATION}] must be a table")
    _check_keys(per, _fields(TrainCfg), f"[train.{SEGMENTATION}]")
    if not any(m in MASK_MODELS for sc in scenes for m in sc.models):
        raise ConfigError(f"[train.{SEGMENTATION}] trains the mask that {' and '.join(MASK_MODELS)} take instead of "
                          "the oracle mask_visib; no scene trains either: add one to models or drop the table")
    return _validate_train(replace(common, **per), f"train.{SEGMENTATION}")


# YAML 1.2 floats (1e-4, 5E3) as TOML reads them: PyYAML implements YAML 1.1, where an exponent needs a dot.
_YAML12_FLOAT = re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?(?:[eE][-+]?[0-9]+)?
                               |[-+]?\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                               |[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$""", re.X)


def _yaml_load(text: str):
    """yaml.safe_load with YAML 1.2's float rule (integers still read as int: their resolver comes first)."""
    import yaml

    class Loader(yaml.SafeLoader):
        pass
    # copy the per-character resolver lists: add_implicit_resolver would append to SafeLoader's shared lists
    Loader.yaml_implicit_resolvers = {k: list(v) for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()}
    Loader.add_implicit_resolver("tag:yaml.org,2002:float", _YAML12_FLOAT, list("-+0123456789."))
    return yaml.load(text, Loader=Loader)


def load_config(path, out_override=None) -> Config:
    """The validated Config of a TOML (or .yaml/.yml) file, its output folder replaced by `out_override` when given;
    ConfigError naming the first problem."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    text = path.read_text()
    try:
        if path.suffix in (".yaml", ".yml"):
            raw = _yaml_load(text) or {}
        else:
            raw = tomllib.loads(text)
    except Exception as e:  # tomllib.TOMLDecodeError, yaml.YAMLError
        raise ConfigError(f"{path} is not valid {'YAML' if path.suffix in ('.yaml', '.yml') else 'TOML'}: {e}") from None
    return parse_config(raw, path, out_override)
