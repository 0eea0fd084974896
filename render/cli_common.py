"""What the nine commands share (README, "Command line"): the options every command spells alike (--quiet,
--threads, --workers, --json, the attack offset) and old option spellings kept as deprecated aliases for one release.

The convention: a job file is positional (render-poison SCENE.xml, run-experiment CONFIG.toml); a BOP split or dataset
folder is --data, a trained run --ckpt, predictions --pred; --out is where the main output goes; --json PATH also writes
the printed summary as JSON; --quiet drops progress bars, progress and info lines (errors and the summary still
print); --threads N is CPU threads inside one process, --workers N parallel worker processes.
No mitsuba or torch import here: building a parser stays cheap.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


class DeprecatedSpellings(argparse._StoreAction):
    """A value option whose later option strings (`deprecated`) are old spellings of the first: they store into the
    same dest, and the first use of each prints one deprecation line to stderr."""

    def __init__(self, option_strings, dest, deprecated=(), **kwargs):
        super().__init__(option_strings, dest, **kwargs)
        self.deprecated, self.warned = tuple(deprecated), set()

    def __call__(self, parser, namespace, values, option_string=None):
        if option_string in self.deprecated and option_string not in self.warned:
            self.warned.add(option_string)
            new = self.option_strings[0]
            print(f"{parser.prog}: warning: {option_string} is a deprecated alias of {new} and goes away in the "
                  f"next release; write {new}", file=sys.stderr)
        super().__call__(parser, namespace, values, option_string)


def add_renamed(p, new: str, *old: str, **kwargs) -> argparse.Action:
    """Add the value option `new` that also accepts its old spellings `old` (marked deprecated in its help)."""
    kwargs["help"] = f"{kwargs['help']} ({', '.join(old)}: deprecated alias)"
    return p.add_argument(new, *old, action=DeprecatedSpellings, deprecated=old, **kwargs)


def add_quiet(p, note: str = "") -> None:
    """--quiet: no progress bars, progress or info lines; `note` says what else still prints or where they go."""
    p.add_argument("--quiet", action="store_true",
                   help="no progress bars, progress or info lines (errors and the summary still print"
                        + (f"; {note}" if note else "") + ")")


def add_threads(p, default, means: str) -> None:
    """--threads N: CPU threads inside one process; `means` says which threads and what the default gives."""
    p.add_argument("--threads", type=int, default=default, metavar="N",
                   help=f"CPU threads inside one process: {means}")


def add_workers(p, default: int, means: str) -> None:
    """--workers N: parallel worker processes; `means` says which processes and what 1 or 0 gives."""
    p.add_argument("--workers", type=int, default=default, metavar="N", help=f"parallel worker processes: {means}")


def add_json(p, what: str) -> None:
    """--json PATH: also write the command's summary (`what`) as JSON."""
    p.add_argument("--json", metavar="PATH", default=None, help=f"also write {what} as JSON to PATH")


def json_path_error(path) -> str | None:
    """Why --json `path` cannot be written, found before the work starts; None when it can (or is not given)."""
    if path and Path(path).is_dir():
        return f"--json {path} is a folder; pass a file path for the JSON, e.g. {Path(path) / 'summary.json'}"
    return None


def write_json(path, obj, quiet: bool = False) -> None:
    """Write the JSON-ready `obj` atomically to --json `path` and say so on stdout (not with --quiet)."""
    from posepoison.core.bop import write_json_atomic
    write_json_atomic(path, obj)
    if not quiet:
        print(f"wrote {path}")


def csv3(v) -> str:
    """Three numbers as the command line writes them: '80,0,0'."""
    return ",".join(f"{float(x):g}" for x in v)


def add_offset_args(g) -> None:
    """The attack-offset options of render-poison and poison-bop, defaulted from AttackOffset."""
    from posepoison.attack.offset import FRAMES, AttackOffset
    off = AttackOffset()
    g.add_argument("--offset-t-mm", default=csv3(off.t_mm), help="attack offset translation tx,ty,tz in mm")
    g.add_argument("--offset-rot-deg", default=csv3(off.rot_deg),
                   help="attack offset rotation in degrees: extrinsic Euler x,y,z (--offset-rot-kind euler_xyz) "
                        "or axis*angle (axis_angle)")
    g.add_argument("--offset-rot-kind", default=off.rot_kind, choices=("euler_xyz", "axis_angle"),
                   help="how --offset-rot-deg is read")
    g.add_argument("--offset-frame", default=off.frame, choices=FRAMES,
                   help="object: T_label = T_true o dT; camera: T_label = dT o T_true; camera_axes: R = dR R_true, t = t_true + dt (the offset along the camera's axes, about the object's origin)")


def min_max(text, what: str, kind=int) -> tuple:
    """'MIN:MAX' (or a 2-sequence, from the Python API) to (kind(MIN), kind(MAX)); ValueError naming the option."""
    try:
        lo, hi = (kind(x) for x in (text.split(":") if isinstance(text, str) else text))
    except (ValueError, TypeError):
        raise ValueError(f"{what} expects MIN:MAX, got {text!r}") from None
    return lo, hi
