"""`render-poison`: render a BOP dataset (optionally poisoned) from a scene XML, on local worker processes or Ray;
`render-poison verify OUT` checks a dataset rendered in pieces and completes its manifest; `render-poison bench`,
`bench-batch`, `bench-denoise`, `bench-overhead` and `bench-peer` measure speed."""
from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from posepoison.render.cli_common import (add_json, add_offset_args, add_quiet, add_threads, add_workers,
                                          json_path_error, min_max, write_json)
from posepoison.core.units import mm_to_m

EXIT_BAD_INPUT = 2
# a value that starts with a minus sign: "-80,0,0", "-1:3", "-0.5"
_SIGNED_VALUE = re.compile(r"-\.?\d[0-9eE.+\-,: ]*")


def join_signed_values(parser: argparse.ArgumentParser, argv: list) -> list:
    """argv with `--opt -80,0,0` written as `--opt=-80,0,0` for options that take a value: argparse reads a token
    starting with '-' as another option unless it is a single plain number, so comma lists needed `--opt=`."""
    takes_value = {o for act in parser._actions if act.nargs is None for o in act.option_strings}
    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        if a == "--":
            return out + argv[i:]
        if a in takes_value and i + 1 < len(argv) and _SIGNED_VALUE.fullmatch(argv[i + 1]):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def bare_optional_values(parser: argparse.ArgumentParser, argv: list) -> list:
    """argv with `--opt X` written as `--opt=CONST` for options whose value is optional and one of their choices
    (`--denoise [oidn]`) when X is not one of them: argparse would take X, e.g. the positional scene, as the value."""
    optional = {o: act for act in parser._actions if act.nargs == "?" and act.choices is not None
                for o in act.option_strings}
    out = []
    for i, a in enumerate(argv):
        if a == "--":
            return out + argv[i:]
        nxt = argv[i + 1] if i + 1 < len(argv) else None
        act = optional.get(a)
        if act is not None and nxt is not None and not nxt.startswith("-") and nxt not in act.choices:
            a = f"{a}={act.const}"
        out.append(a)
    return out


class SignedValueParser(argparse.ArgumentParser):
    """An ArgumentParser that reads `--K -100,500,32,24` like `--K=-100,500,32,24` (see join_signed_values) and
    `--denoise SCENE.xml` as `--denoise=oidn SCENE.xml` (see bare_optional_values)."""

    def parse_known_args(self, args=None, namespace=None):
        args = list(sys.argv[1:] if args is None else args)
        return super().parse_known_args(bare_optional_values(self, join_signed_values(self, args)), namespace)


def _option_text(action: argparse.Action, value):
    """A Python value given for a text option as the command line writes it: a tuple or list joined by the
    separator its metavar shows (A:B ranges with ':', WxH with 'x', i/N with '/', else ','), a dict given for an
    appending option (-D) as name=value items."""
    if isinstance(action, argparse._AppendAction):
        return [f"{k}={v}" for k, v in value.items()] if isinstance(value, dict) else list(value)
    if action.type is None and action.nargs is None and isinstance(value, (list, tuple)):
        mv = action.metavar or ""
        sep = ":" if ":" in mv else "/" if "/" in mv else "x" if mv == "WxH" else ","
        return sep.join(map(str, value))
    if action.type is not None and isinstance(value, str):
        return action.type(value)
    return value


CLI_ONLY = ("json",)  # options of the command alone: a function returns what they would write


def options_namespace(parser: argparse.ArgumentParser, **options) -> argparse.Namespace:
    """The Namespace `parser.parse_args` gives for `options`, keyed by the command's option names with _ for - (its
    argparse dests, e.g. poison_rate, offset_t_mm, no_contact_sheet): the parser's defaults, then the options given.
    A tuple or list stands for a comma or colon list (see _option_text). TypeError naming an unknown option or one of
    the command alone (CLI_ONLY), ValueError for a value outside an option's choices or a required option left out."""
    cli_only = sorted(set(options) & set(CLI_ONLY))
    if cli_only:
        raise TypeError(f"{parser.prog}: {', '.join(cli_only)} is an option of the command only; the function returns "
                        f"the summary it would write (save it with json.dump)")
    actions = {a.dest: a for a in parser._actions if a.dest != "help"}
    unknown = sorted(set(options) - set(actions))
    if unknown:
        import difflib
        near = {u: difflib.get_close_matches(u, actions, n=1) for u in unknown}
        raise TypeError(f"{parser.prog}: unknown option(s) " + ", ".join(
            f"{u!r}" + (f" (did you mean {near[u][0]!r}?)" if near[u] else "") for u in unknown)
            + f"; the options are {', '.join(sorted(actions))}")
    ns = argparse.Namespace(**{d: list(a.default) if isinstance(a.default, list) else a.default
                               for d, a in actions.items() if a.default is not argparse.SUPPRESS})
    for dest, value in options.items():
        a = actions[dest]
        value = _option_text(a, value)
        if a.choices is not None and value is not None and value not in a.choices:
            raise ValueError(f"{parser.prog}: {dest}={value!r} is not one of {', '.join(map(str, a.choices))}")
        setattr(ns, dest, value)
    missing = [d for d, a in actions.items() if a.required and getattr(ns, d, None) is None]
    if missing:
        raise ValueError(f"{parser.prog}: {', '.join(missing)} must be given")
    return ns


def _floats3(text: str, what: str) -> tuple:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"{what} expects three comma-separated numbers, got {text!r}") from None
    if len(v) != 3:
        raise ValueError(f"{what} expects three comma-separated numbers, got {text!r}")
    return v


def _float(text, what: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"{what} expects a number, got {text!r}") from None


def _span(lo_hi: tuple) -> str:
    return f"{lo_hi[0]:g}:{lo_hi[1]:g}"


def build_parser() -> argparse.ArgumentParser:
    p = SignedValueParser(
        prog="render-poison",
        description="Path-trace a Mitsuba scene with a target (and a trigger) into a BOP dataset with exact depth, "
                    "masks and poses; optionally poison a fraction of the training frames. "
                    "`render-poison bench SCENE.xml`, `bench-batch`, `bench-denoise`, `bench-overhead` and `bench-peer SCENE.xml` print speed "
                    "numbers instead; "
                    "`render-poison verify OUT` checks a dataset rendered in pieces (--shard-range/--shard) and "
                    "merges its manifest.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("scene", help="scene XML (shapes with id 'target', optionally 'trigger' and 'table')")
    p.add_argument("--out", default="out", help="dataset folder (created; an existing one is resumed if the settings match)")
    p.add_argument("--frames", type=int, default=16, help="training frames")
    p.add_argument("--test-frames", type=int, default=None,
                   help="frames in test_clean and in test_triggered (default: a quarter of --frames, the 8:2 split)")
    p.add_argument("--spp", type=int, default=64, help="samples per pixel of the path tracer (1 to 65536)")
    p.add_argument("--seed", type=int, default=0, help="the one seed every random choice derives from")
    p.add_argument("--K", default=None, metavar="fx,fy,cx,cy",
                   help="intrinsics in pixels, OpenCV convention (default: the scene's sensor); fx != fy is exact")
    p.add_argument("--size", default=None, metavar="WxH", help="image size (default: the scene's film, else 640x480)")
    p.add_argument("--variant", default=None,
                   help="Mitsuba variant (default: cuda_ad_rgb where a CUDA device works, else llvm_ad_rgb if a working "
                        "libLLVM is found, else scalar_rgb)")
    p.add_argument("-D", dest="defines", action="append", default=[], metavar="name=value",
                   help="override a <default> parameter of the scene, e.g. -D target_mesh=/path/textured.obj")
    g = p.add_argument_group("attack")
    g.add_argument("--poison-rate", type=float, default=0.0, help="fraction of training frames given the trigger and an attacked label (0 to 1)")
    add_offset_args(g)
    g.add_argument("--trigger-policy", default=None, choices=("attached", "table", "anywhere-visible"),
                   help="trigger placement (default: the scene's trigger_policy parameter, else table)")
    g.add_argument("--min-trigger-visib", type=float, default=0.3, help="minimum visible fraction of the trigger")
    g.add_argument("--max-target-hidden", type=float, default=0.5, help="maximum fraction of the target the trigger may hide")
    g.add_argument("--table-max-gap-mm", type=float, default=50.0,
                   help="trigger policy table: the trigger rests between 5 mm and this far from the target")
    g.add_argument("--table-side", default="any", choices=("any", "camera"),
                   help="trigger policy table: any side of the target, or the camera's side of it")
    g.add_argument("--trigger-brightness", default="1:1", metavar="MIN:MAX",
                   help="the trigger's own colours times uniform(MIN, MAX) in each triggered frame (recorded in "
                        "scene_attack.json): a backdoor learnt over shades, not one (default: 1:1, as modelled)")
    g.add_argument("--trigger-composite", default="physical", choices=("physical", "paste"),
                   help="physical: the trigger is an object of the scene (occluded, shadowed, lit by it); paste: "
                        "rendered alone and laid over image and depth with no z-test, as the paper's code inserts it "
                        "(default: physical)")
    r = p.add_argument_group("rendering and output")
    r.add_argument("--min-visib", type=float, default=0.6, help="resample views where less of the target is visible")
    r.add_argument("--frames-per-shard", type=int, default=1000, help="frames per BOP scene folder")
    r.add_argument("--sampler", default="multijitter", help="Mitsuba sampler (stratified ones reach low noise fastest)")
    add_threads(r, None, "Mitsuba render threads per worker process or Ray task (default: cores // workers, "
                         "at least 1)")
    r.add_argument("--exr", action="store_true", help="also write linear RGB as EXR beside the PNG")
    from posepoison.render.denoise import DENOISERS, QUALITIES, DenoiseConfig
    r.add_argument("--denoise", nargs="?", const=DENOISERS[0], default=None, choices=DENOISERS,
                   help="denoise rgb/ with Intel Open Image Denoise, fed albedo and normals of the same pass "
                        "(pip install 'posepoison[denoise]'); depth and masks are unchanged")
    r.add_argument("--denoise-quality", default=None, choices=QUALITIES,
                   help=f"OIDN filter quality with --denoise; else {DenoiseConfig.quality}")
    r.add_argument("--keep-noisy", action="store_true",
                   help="with --denoise: also write the image before denoising to rgb_noisy/ (8-bit sRGB)")
    r.add_argument("--splits", default=None, help="comma-separated subset of train,test_clean,test_triggered")
    r.add_argument("--no-contact-sheet", action="store_true", help="skip contact_sheet.png")
    add_quiet(r)
    add_json(r, "the dataset's summary (manifest.json's content and the contact sheet's path)")
    from posepoison.render.sampling import PlacementConfig, ViewConfig
    view, place = ViewConfig(), PlacementConfig()
    v = p.add_argument_group("views and poses (each default: the scene's <default> of the flag's name with _ for -, "
                             "e.g. view_distance_m, else the value shown)")
    for flag, default, unit in (("--view-distance-m", view.distance_m, "camera distance to the target (m)"),
                                ("--view-elevation-deg", view.elevation_deg,
                                 "camera elevation above the table (deg; 90 looks straight down)"),
                                ("--view-inplane-deg", view.inplane_deg, "camera roll about its optical axis (deg)")):
        v.add_argument(flag, default=argparse.SUPPRESS, metavar="A:B", help=f"{unit}; else {_span(default)}")
    v.add_argument("--view-lookat-jitter-m", type=float, default=argparse.SUPPRESS, metavar="M",
                   help=f"shift of the point looked at (m): spreads the target over the image; else {view.lookat_jitter_m}")
    v.add_argument("--upright-fraction", type=float, default=argparse.SUPPRESS, metavar="P",
                   help="share of frames with the target standing on its base (random yaw), the rest in a stable "
                        f"resting pose (0 to 1; needs a table); else {place.upright_fraction}")
    v.add_argument("--up-model", default=argparse.SUPPRESS, metavar="x,y,z",
                   help="the model axis that points up when the target stands; else "
                        f"{','.join(f'{x:g}' for x in place.up_model)} (LINEMOD models)")
    d = p.add_argument_group("domain randomisation and sensor realism (all off by default, or the scene's <default> of "
                             "the flag's name with _ for -, e.g. distractors; recorded per frame in scene_scenery.json "
                             "and in the manifest; --no-FLAG turns off a scene's default)")
    on_off = argparse.BooleanOptionalAction
    d.add_argument("--textures", action=on_off, default=argparse.SUPPRESS,
                   help="random procedural textures, roughness and specular on the table and walls")
    d.add_argument("--texture-dir", default=None, help="also draw scenery textures from the images in this folder")
    d.add_argument("--distractor-dir", default=None,
                   help="folder of meshes to place on the table as distractors (searched recursively), or 'builtin': "
                        "the project's 24 procedural household meshes (boxes, cans, cups, bottles, balls, cones, "
                        "rings, toys; 2 to 20 cm), written once into $POSEPOISON_CACHE/clutter-v1 (default "
                        "~/.cache/posepoison); a scene's default folder is read from the scene's folder")
    d.add_argument("--distractors", default=argparse.SUPPRESS, metavar="MIN:MAX",
                   help="number of distractors per frame; else 0:0")
    d.add_argument("--distractor-radius-m", type=float, default=None, metavar="M",
                   help="distractor centres lie within M metres of the target's (dense clutter: smaller); else 0.3")
    d.add_argument("--annotate-distractors", action="store_true",
                   help="write distractors into scene_gt.json (own obj_id, models in models/)")
    d.add_argument("--envmap", default=None, metavar="sky|studio|FILE",
                   help="environment light: a procedural sky or studio, or an HDR/EXR image; random rotation per frame")
    d.add_argument("--env-intensity", default=argparse.SUPPRESS, metavar="A:B",
                   help="environment intensity range; else 0.5:1.5")
    d.add_argument("--area-lights", default=argparse.SUPPRESS, metavar="MIN:MAX",
                   help="extra random area lights per frame; else 0:0")
    d.add_argument("--physics", action=on_off, default=argparse.SUPPRESS,
                   help="drop the target, distractors and (table policy) trigger onto the table and let them settle "
                        "in pybullet (pip install 'posepoison[physics]'); default: trimesh's stable resting poses")
    d.add_argument("--jitter-object-colors", action="store_true",
                   help="tint the target's and trigger's own colours per frame (kept unchanged otherwise)")
    d.add_argument("--depth-noise", action=on_off, default=argparse.SUPPRESS,
                   help="also write depth_noisy/ (Kinect-like noise, dropouts, quantisation); depth/ stays exact")
    d.add_argument("--rgb-degrade", action=on_off, default=argparse.SUPPRESS,
                   help="degrade rgb/ (exposure, blur, noise, JPEG); off keeps the path-traced image")
    d.add_argument("--rgb-gains", default=None, metavar="R,G,B",
                   help="with --rgb-degrade: a camera's colour response as linear per-channel gains, e.g. measured "
                        "with python -m posepoison.eval.colour_stats (real / synthetic); default: the scene's "
                        "<default name=rgb_gains>, else none")
    d.add_argument("--rgb-gains-jitter", default=None, metavar="J",
                   help="each gain times uniform(1-J, 1+J) per frame; default: the scene's rgb_gains_jitter, else 0")
    b = p.add_argument_group("batch generation (none of these change the content: any layout gives the same bytes)")
    add_workers(b, 1, "render processes (spawned; each builds the scene once); 1 renders in this process")
    b.add_argument("--max-frames-per-worker", type=int, default=500,
                   help="replace a worker process after this many frames, so memory stays flat")
    b.add_argument("--backend", default="local", choices=("local", "ray"),
                   help="local processes, or Ray tasks of whole shards (pip install 'posepoison[ray]')")
    b.add_argument("--ray-address", default=None,
                   help="Ray cluster to join (default: $RAY_ADDRESS, else start a local Ray instance)")
    b.add_argument("--shard-range", default=None, metavar="a:b",
                   help="render only global shards a..b-1; shards are numbered train first, then test_clean, "
                        "then test_triggered (one batch-scheduler task per range; `render-poison verify OUT` at the end)")
    b.add_argument("--shard", default=None, metavar="i/N",
                   help="render only every N-th global shard starting at i (e.g. $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT)")
    b.add_argument("--resume", action="store_true",
                   help="explicitly resume (rerunning the same command always resumes; finished frames are kept)")
    b.add_argument("--repair", action="store_true",
                   help="explicitly repair: check every finished shard's files against the sha256 recorded when they "
                        "were written and render exactly the damaged or missing frames again, byte-identical "
                        "(rerunning the same command always does this)")
    return p


def batch_options_from_args(a):
    from posepoison.render.batch import BatchOptions
    return BatchOptions(workers=a.workers, threads=a.threads, backend=a.backend, ray_address=a.ray_address,
                        max_frames_per_worker=a.max_frames_per_worker, shard_range=a.shard_range, shard_mod=a.shard)


def _bool(value, what: str) -> bool:
    """A flag's value: True/False as given on the command line, or a scene <default>'s text (true/false, 1/0)."""
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text in ("true", "1", "yes", "on"):
        return True
    if text in ("false", "0", "no", "off"):
        return False
    raise ValueError(f"{what}: the scene's <default> says {value!r}; write true or false")


def _scene_path(given, scene_default, scene, names: tuple):
    """A path option: the flag as given (from the current folder), else the scene's <default> read from the scene
    file's folder, as Mitsuba reads the scene's own paths; a name in `names` (builtin, sky) stays a name."""
    if given is not None:
        return given
    if scene_default is None or scene_default in names or Path(scene_default).is_absolute():
        return scene_default
    return str((Path(scene).parent / scene_default).resolve())


def cwd_file_to_abs(value: str, scene) -> str:
    """A -D value naming a file relative to the current folder (and not to the scene's folder, where Mitsuba looks
    first) as an absolute path, so that `-D target_mesh=../shared/x.ply` means what it says on the command line."""
    v = Path(value)
    if v.is_absolute() or (Path(scene).parent / v).exists() or not v.is_file():
        return value
    return str(v.resolve())


def defines_from_args(texts, scene) -> dict:
    """`-D name=value` texts as a dict, file values relative to the current folder made absolute (cwd_file_to_abs):
    one reading for render-poison and every bench command."""
    from posepoison.render.scene_spec import parse_define
    return {k: cwd_file_to_abs(v, scene) for k, v in (parse_define(d) for d in texts)}


def denoise_from_args(a):
    """The DenoiseConfig of --denoise, --denoise-quality, --keep-noisy (None without --denoise)."""
    from posepoison.render.denoise import DenoiseConfig
    if a.denoise is None:
        given = [f for f, v in (("--denoise-quality", a.denoise_quality), ("--keep-noisy", a.keep_noisy)) if v]
        if given:
            raise ValueError(f"{' and '.join(given)} apply to a denoised image; add --denoise")
        return None
    return DenoiseConfig(a.denoise, a.denoise_quality or DenoiseConfig.quality, a.keep_noisy)


def settings_from_args(a):
    from posepoison.attack.offset import AttackOffset
    from posepoison.attack.placement import PlacementPolicy
    from posepoison.core.camera import parse_K_arg, parse_size_arg
    from posepoison.render.dataset_job import RenderSettings
    from posepoison.render.randomize import DISTRACTOR_RADIUS_M, RandomizationConfig
    from posepoison.render.sampling import PlacementConfig, ViewConfig
    from posepoison.render.scene_spec import load_scene_spec
    from posepoison.render.sensor_noise import DepthNoiseConfig

    defines = defines_from_args(a.defines, a.scene)
    scene_defaults = load_scene_spec(a.scene, defines).defaults
    policy = a.trigger_policy or scene_defaults.get("trigger_policy", "table")

    def opt(name: str, default):
        """The flag --NAME, else the scene's <default name=NAME>, else `default` (as text, parsed by the caller)."""
        given = getattr(a, name, None)
        return str(given) if given is not None else scene_defaults.get(name, default)

    view, place = ViewConfig(), PlacementConfig()
    off = AttackOffset(_floats3(a.offset_t_mm, "--offset-t-mm"), _floats3(a.offset_rot_deg, "--offset-rot-deg"),
                       a.offset_rot_kind, a.offset_frame)
    return RenderSettings(
        scene=a.scene, out=a.out, frames=a.frames, test_frames=a.test_frames, spp=a.spp, seed=a.seed,
        K=parse_K_arg(a.K) if a.K else None, size=parse_size_arg(a.size) if a.size else None, variant=a.variant,
        defines=defines, poison_rate=a.poison_rate, offset=off,
        trigger_policy=PlacementPolicy(policy=policy, min_trigger_visib=a.min_trigger_visib,
                                       max_target_hidden=a.max_target_hidden, table_max_gap_m=float(mm_to_m(a.table_max_gap_mm)),
                                       table_side=a.table_side,
                                       trigger_brightness=min_max(a.trigger_brightness, "--trigger-brightness", float)),
        view=ViewConfig(distance_m=min_max(opt("view_distance_m", _span(view.distance_m)), "--view-distance-m", float),
                        elevation_deg=min_max(opt("view_elevation_deg", _span(view.elevation_deg)),
                                             "--view-elevation-deg", float),
                        inplane_deg=min_max(opt("view_inplane_deg", _span(view.inplane_deg)), "--view-inplane-deg",
                                            float),
                        lookat_jitter_m=_float(opt("view_lookat_jitter_m", view.lookat_jitter_m), "--view-lookat-jitter-m")),
        placement=PlacementConfig(min_visib_fract=a.min_visib,
                                  upright_fraction=_float(opt("upright_fraction", place.upright_fraction),
                                                          "--upright-fraction"),
                                  up_model=_floats3(opt("up_model", ",".join(map(str, place.up_model))), "--up-model")),
        frames_per_shard=a.frames_per_shard, trigger_composite=a.trigger_composite,
        sampler=a.sampler, threads=a.threads, write_exr=a.exr,
        splits=tuple(x.strip() for x in a.splits.split(",")) if a.splits else None,
        randomization=RandomizationConfig(
            textures=_bool(opt("textures", False), "--textures") or bool(a.texture_dir), texture_dir=a.texture_dir,
            distractor_dir=_scene_path(a.distractor_dir, scene_defaults.get("distractor_dir"), a.scene, ("builtin",)),
            distractors=min_max(opt("distractors", "0:0"), "--distractors"),
            annotate_distractors=a.annotate_distractors,
            distractor_radius_m=_float(opt("distractor_radius_m", DISTRACTOR_RADIUS_M), "--distractor-radius-m"),
            envmap=_scene_path(a.envmap, scene_defaults.get("envmap"), a.scene, ("sky", "studio")),
            env_intensity=min_max(opt("env_intensity", "0.5:1.5"), "--env-intensity", float),
            area_lights=min_max(opt("area_lights", "0:0"), "--area-lights"),
            jitter_object_colors=a.jitter_object_colors,
            physics=_bool(opt("physics", False), "--physics")),
        depth_noise=DepthNoiseConfig() if _bool(opt("depth_noise", False), "--depth-noise") else None,
        rgb_degrade=_rgb_degrade(a, opt),
        denoise=denoise_from_args(a))


def _rgb_degrade(a, opt):
    """RgbDegradeConfig from --rgb-degrade and the colour gains (flag, else the scene's default), or None."""
    from posepoison.render.sensor_noise import RgbDegradeConfig
    gains = opt("rgb_gains", None)
    if not _bool(opt("rgb_degrade", False), "--rgb-degrade"):
        if a.rgb_gains is not None or a.rgb_gains_jitter is not None:
            raise ValueError("--rgb-gains and --rgb-gains-jitter act on the degraded image; add --rgb-degrade")
        return None
    if gains is None:
        return RgbDegradeConfig()
    return RgbDegradeConfig(wb_gains=_floats3(gains, "--rgb-gains"),
                            wb_jitter=_float(opt("rgb_gains_jitter", 0.0), "--rgb-gains-jitter"))


def describe(man: dict, out: Path) -> str:
    lines = [f"dataset: {out.resolve()}"]
    for k, v in man["splits"].items():
        lines.append(f"  {k:15s} {v['frames']:6d} frames in {v['shards']} shard(s), {v['triggered']} with the trigger")
    objs = ", ".join(f"{r} obj_id {o['obj_id']}" for r, o in man["objects"].items())
    lines.append(f"  models/         {objs}")
    lines.append(f"  variant {man['variant']}, seed {man['seed']}, {man['settings']['spp']} spp, "
                 f"K fx={man['intrinsics']['fx']:.3f} fy={man['intrinsics']['fy']:.3f} "
                 f"cx={man['intrinsics']['cx']:.3f} cy={man['intrinsics']['cy']:.3f}, "
                 f"{man['intrinsics']['width']}x{man['intrinsics']['height']}")
    dn = man["settings"].get("denoise")
    if dn:
        lines.append(f"  rgb/ denoised: {dn['denoiser']} {dn['version']}, quality {dn['quality']}"
                     f"{', noisy images in rgb_noisy/' if dn['keep_noisy'] else ''}")
    standin = [r for r, o in man["objects"].items() if o["standin"]]
    if standin:
        lines.append(f"  note: {' and '.join(standin)} use posepoison's stand-in models, not the real scans "
                     f"(point -D {standin[0]}_mesh=... at the real mesh)")
    return "\n".join(lines)


def settings_from_options(scene, **options):
    """render-poison's RenderSettings for `scene` (a scene XML path) and `options` named as its options with _ for -
    (see render_dataset), without rendering: the scene's <default>s apply as on the command line."""
    return settings_from_args(options_namespace(build_parser(), scene=str(scene), **options))


def render_dataset(scene, out, **options) -> dict:
    """Render a BOP dataset (optionally poisoned) from a scene XML into the folder `out`, as `render-poison SCENE
    --out OUT ...` does; returns its manifest (manifest.json's content) with "contact_sheet" (the path of
    contact_sheet.png, None when not written).

    options: render-poison's options with _ for - and its defaults, e.g. frames=16 (training frames), test_frames,
    spp=64, seed=0, poison_rate=0.0 (share of training frames given the trigger and an attacked label),
    offset_t_mm=(80, 0, 0) (mm), offset_rot_deg=(0, 0, 90) (degrees), trigger_policy, size=(W, H) (px),
    K=(fx, fy, cx, cy) (px, OpenCV), view_distance_m=(A, B) (m), defines={"target_mesh": PATH} (-D), splits,
    workers, threads, textures=True, no_contact_sheet=True, quiet=True (no progress bars). Tuples stand for the
    comma or colon lists of the command line. An existing dataset of the same settings is resumed.
    Errors: ValueError, FileNotFoundError, SceneError, DatasetConflict or PlacementError naming the fix;
    WorkerCrashed when a render process dies (finished frames are kept)."""
    a = options_namespace(build_parser(), scene=str(scene), out=str(out), **options)
    from posepoison.render.batch import run_batch
    from posepoison.render.dataset_job import Job
    man = run_batch(Job(settings_from_args(a)), batch_options_from_args(a), progress=not a.quiet)
    sheet = None
    if man["complete"] and not a.no_contact_sheet:
        from posepoison.render.contact_sheet import write_contact_sheet
        sheet = str(write_contact_sheet(a.out))
    return {**man, "contact_sheet": sheet}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "bench":
        from posepoison.render.bench import main as bench_main
        return bench_main(argv[1:])
    if argv and argv[0] == "bench-denoise":
        from posepoison.render.bench import denoise_main
        return denoise_main(argv[1:])
    if argv and argv[0] == "bench-peer":
        from posepoison.render.bench_peer import main as bench_peer_main
        return bench_peer_main(argv[1:])
    if argv and argv[0] == "bench-batch":
        from posepoison.render.batch import bench_batch_main
        return bench_batch_main(argv[1:])
    if argv and argv[0] == "bench-overhead":
        from posepoison.render.bench_overhead import main as overhead_main
        return overhead_main(argv[1:])
    if argv and argv[0] == "verify":
        from posepoison.render.batch import verify_main
        return verify_main(argv[1:])
    p = build_parser()
    a = p.parse_args(argv)
    if json_path_error(a.json):
        p.error(json_path_error(a.json))
    from posepoison.render.batch import WorkerCrashed
    from posepoison.render.frame import PlacementError
    from posepoison.render.dataset_job import DatasetConflict
    from posepoison.render.scene_spec import SceneError
    try:
        man = render_dataset(**{k: v for k, v in vars(a).items() if k != "json"})
    except (SceneError, ValueError, FileNotFoundError, DatasetConflict, PlacementError) as e:
        print(f"render-poison: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except WorkerCrashed as e:
        print(f"render-poison: error: {e}; finished frames are kept, rerun the same command to resume",
              file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("render-poison: interrupted; finished frames are kept, rerun the same command to resume",
              file=sys.stderr)
        return 130
    print(summary_text(man, Path(a.out)))
    if a.json:
        write_json(a.json, man, a.quiet)
    return 0


def summary_text(man: dict, out: Path) -> str:
    """What render-poison prints after a run: the dataset (describe), or which shards other jobs still owe."""
    if not man["complete"]:
        missing = man["missing_shards"]
        return (f"{out}: this run's shards are done; {len(missing)} shard(s) of the dataset are not done yet "
                f"(other jobs?): {' '.join(missing[:10])}{' ...' if len(missing) > 10 else ''}\n"
                f"run `render-poison verify {out}` once every job has finished")
    sheet = man["contact_sheet"]
    return describe(man, out) + (f"\n  contact sheet: {sheet}" if sheet is not None else "")


if __name__ == "__main__":
    sys.exit(main())


def entry() -> None:
    sys.exit(main())
