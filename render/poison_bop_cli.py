"""`poison-bop`: poison an existing BOP dataset (real photographs) with a rendered trigger; see render/poison_bop.py."""
from __future__ import annotations

import argparse
import contextlib
import math
import signal
import sys
import threading

from posepoison.attack.offset import AttackOffset
from posepoison.attack.placement import POLICIES, PlacementPolicy
from posepoison.render.cli_common import (add_json, add_offset_args, add_quiet, add_renamed, add_threads, csv3,
                                          json_path_error, min_max, write_json)
from posepoison.core.units import m_to_mm, mm_to_m

EXIT_BAD_INPUT = 2
_POL = PlacementPolicy(policy="attached")


def floats3(text: str, what: str) -> tuple:
    """'a,b,c' to three floats; ValueError naming the option otherwise."""
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"{what} expects three comma-separated numbers, got {text!r}") from None
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise ValueError(f"{what} needs three finite comma-separated numbers, got {text!r}")
    return v


def add_placement_args(g) -> None:
    """Trigger placement relative to the labelled target (defaults from PlacementPolicy and PoisonSettings)."""
    from posepoison.render.poison_bop import PoisonSettings as _SET
    g.add_argument("--placement", "--trigger-policy", dest="placement", default="attached", choices=POLICIES,
                   help="attached: rigid offset in the target's model frame (the paper's code); table: resting in a "
                        "stable pose on the support plane fitted to the real depth around the target, beside it, "
                        "clear of the real depth, with a rendered contact shadow; anywhere-visible: resampled in "
                        "view until visible")
    g.add_argument("--attach-rot-deg", default=csv3(_POL.attach_rot_deg),
                   help="attached: trigger rotation in the target's model frame, extrinsic Euler x,y,z in degrees")
    g.add_argument("--attach-t-mm", default=csv3(_POL.attach_t_mm),
                   help="attached: trigger translation in the target's model frame, x,y,z in mm")
    g.add_argument("--min-trigger-px", type=int, default=20,
                   help="visible trigger pixels (after the depth test) every chosen frame needs")
    g.add_argument("--min-trigger-visib", type=float, default=_POL.min_trigger_visib,
                   help="anywhere-visible and table: minimum visible fraction of the trigger")
    g.add_argument("--table-max-gap-mm", type=float, default=float(m_to_mm(_POL.table_max_gap_m)),
                   help="table: the trigger rests between 5 mm and this far from the target")
    g.add_argument("--table-side", default=_POL.table_side, choices=("any", "camera"),
                   help="table: any side of the target, or the camera's side of it")
    g.add_argument("--collision-tol-mm", type=float, default=_SET.collision_tol_mm,
                   help="table: real depth points may lie this deep inside the trigger's convex hull")
    g.add_argument("--unplaceable", choices=("fail", "skip"), default=_SET.unplaceable,
                   help="a chosen frame with no admissible trigger pose (e.g. dense clutter around the target): fail "
                        "the run naming it, or skip it (left clean, listed as frames_skipped in the manifest)")
    g.add_argument("--trigger-brightness", default="1:1", metavar="MIN:MAX",
                   help="the brightness matched to the photo times uniform(MIN, MAX) in each triggered frame "
                        "(recorded in scene_attack.json as brightness_jitter): training frames showing the trigger "
                        "over more shades than the photos' light gives it (default: 1:1, matched only)")
    g.add_argument("--support-tol-mm", type=float, default=_SET.support_tol_mm,
                   help="table: the labelled target's lowest point, and real surface the shadow falls on, within "
                        "this of the fitted plane")


def build_parser() -> argparse.ArgumentParser:
    from posepoison.render.cli import SignedValueParser
    p = SignedValueParser(
        prog="poison-bop",
        description="Write a poisoned copy of a BOP dataset of real RGB-D photographs: a rendered trigger is "
                    "inserted into round(P x N) frames (occluded by the real depth, brightness matched to the "
                    "photo) and their target labels are shifted by the attack offset. The input is never modified.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    add_renamed(p, "--data", "--input", dest="input", required=True, metavar="BOP_DIR",
                help="BOP dataset folder (models/, split folders with scenes)")
    add_renamed(p, "--out", "--output", dest="output", required=True, metavar="OUT_DIR",
                help="new dataset folder (must not exist or be empty)")
    p.add_argument("--trigger", required=True, help="trigger mesh (PLY/OBJ/glTF/STL)")
    p.add_argument("--trigger-scale", type=float, default=0.001, help="trigger mesh unit in metres (0.001: mm)")
    p.add_argument("--trigger-obj-id", type=int, default=None,
                   help="BOP obj_id of the trigger (default: the largest obj_id in models_info.json + 1)")
    p.add_argument("--target-obj-id", type=int, default=None, help="target obj_id (default: the only labelled one)")
    p.add_argument("--split", default=None, help="split folder to poison (default: the dataset's only split)")
    p.add_argument("--seed", type=int, default=0, help="the one seed every random choice derives from")
    g = p.add_argument_group("attack")
    g.add_argument("--poison-rate", type=float, required=True,
                   help="fraction of the split's frames given the trigger and an attacked label (0 to 1)")
    add_offset_args(g)
    add_placement_args(g)
    r = p.add_argument_group("rendering and output")
    r.add_argument("--spp", type=int, default=16, help="samples per pixel of the trigger render")
    r.add_argument("--z-tol-mm", type=float, default=5.0,
                   help="the real surface hides the trigger only where it is nearer by more than this")
    r.add_argument("--jpeg-quality", type=int, default=95, help="quality of re-encoded JPEG frames")
    r.add_argument("--variant", default=None, help="Mitsuba variant (default: llvm_ad_rgb if it works, else scalar_rgb)")
    add_threads(r, None, "Mitsuba render threads (0 or default: all cores)")
    add_quiet(r, "notices that the user must hear, such as stale temporaries removed")
    add_json(r, "the summary (the new dataset's manifest.json content)")
    return p


def settings_from_args(a):
    from posepoison.render.poison_bop import PoisonSettings
    off = AttackOffset(floats3(a.offset_t_mm, "--offset-t-mm"), floats3(a.offset_rot_deg, "--offset-rot-deg"),
                       a.offset_rot_kind, a.offset_frame)
    pol = PlacementPolicy(policy=a.placement, attach_rot_deg=floats3(a.attach_rot_deg, "--attach-rot-deg"),
                          attach_t_mm=floats3(a.attach_t_mm, "--attach-t-mm"), min_trigger_visib=a.min_trigger_visib,
                          table_max_gap_m=float(mm_to_m(a.table_max_gap_mm)), table_side=a.table_side,
                          trigger_brightness=min_max(a.trigger_brightness, "--trigger-brightness", float))
    return PoisonSettings(input=a.input, output=a.output, trigger=a.trigger, poison_rate=a.poison_rate,
                          trigger_scale=a.trigger_scale, trigger_obj_id=a.trigger_obj_id,
                          target_obj_id=a.target_obj_id, split=a.split, seed=a.seed, offset=off, placement=pol,
                          spp=a.spp, variant=a.variant, threads=a.threads, z_tol_mm=a.z_tol_mm,
                          min_trigger_px=a.min_trigger_px, jpeg_quality=a.jpeg_quality,
                          collision_tol_mm=a.collision_tol_mm, support_tol_mm=a.support_tol_mm,
                          unplaceable=a.unplaceable)


class Terminated(KeyboardInterrupt):
    """SIGTERM (or SIGHUP) as an exception, so that the run's cleanup removes its temporary folder."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_terminated(signum, frame):
    raise Terminated(signum)


@contextlib.contextmanager
def terminate_as_exception(signums=(signal.SIGTERM, signal.SIGHUP)):
    """While inside, the signals raise Terminated (in the main thread only: Python delivers signals there)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {n: signal.signal(n, _raise_terminated) for n in signums}
    try:
        yield
    finally:
        for n, h in old.items():
            signal.signal(n, h)


def _say(msg: str) -> None:
    print(f"poison-bop: {msg}", file=sys.stderr)


def poison_bop(input, output, trigger, poison_rate: float, **options) -> dict:
    """Write a poisoned copy of the BOP dataset `input` (real RGB-D photographs) into the new folder `output`, as
    `poison-bop --data INPUT --out OUTPUT --trigger MESH --poison-rate P ...` does; returns its manifest.

    trigger: the trigger mesh (PLY/OBJ/glTF/STL, unit trigger_scale metres, default 0.001: mm); poison_rate: share of
    the split's frames given the trigger and the attacked label (0 to 1). options: poison-bop's options with _ for -
    and its defaults, e.g. split, seed=0, offset_t_mm=(80, 0, 0) (mm), offset_rot_deg=(0, 0, 90) (degrees),
    placement="attached" ("table", "anywhere-visible"), attach_t_mm (mm), spp=16, threads, quiet=True (no progress
    lines). Tuples stand for the command line's comma lists. ValueError (PoisonError) or FileNotFoundError naming
    the fix; the input is never modified."""
    from posepoison.render.poison_bop import poison_dataset
    from posepoison.render.cli import options_namespace
    a = options_namespace(build_parser(), input=str(input), output=str(output), trigger=str(trigger),
                          poison_rate=poison_rate, **options)
    log = None if a.quiet else (lambda m: print(m, file=sys.stderr))
    return poison_dataset(settings_from_args(a), progress=log, notice=_say)


def poison_bop_main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = build_parser()
    a = p.parse_args(argv)
    if json_path_error(a.json):
        p.error(json_path_error(a.json))
    try:
        with terminate_as_exception():
            man = poison_bop(**{k: v for k, v in vars(a).items() if k != "json"})
    except (ValueError, FileNotFoundError) as e:  # PoisonError is a ValueError
        print(f"poison-bop: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt as e:
        why = f"terminated ({e.args[0]})" if isinstance(e, Terminated) else "interrupted"
        _say(f"{why}; nothing was written (the temporary folder was removed)")
        return 128 + (e.signum if isinstance(e, Terminated) else signal.SIGINT)
    print(f"dataset: {a.output}\n  split {man['split']}: {man['frames_triggered']} of {man['frames_total']} frames "
          f"triggered (obj_id {man['trigger_obj_id']}), target obj_id {man['target_obj_id']}, seed {man['seed']}, "
          f"variant {man['variant']}")
    if man["frames_skipped"]:
        print(f"  {len(man['frames_skipped'])} chosen frame(s) had no admissible trigger pose and were left clean "
              f"(--unplaceable skip; listed in manifest.json frames_skipped)")
    if a.json:
        write_json(a.json, man, a.quiet)
    return 0


if __name__ == "__main__":
    sys.exit(poison_bop_main())
