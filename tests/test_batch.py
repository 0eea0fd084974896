"""Batch generation: any number of workers, a killed-and-resumed run, Ray, and shard ranges all give the same bytes."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from helpers import DEFAULT_SCENE

# 10 train frames in 4 shards (3, 3, 3, 1), test_clean and test_triggered 2 frames each: 6 shards, 14 frames
ARGS = [str(DEFAULT_SCENE), "--frames", "10", "--test-frames", "2", "--frames-per-shard", "3", "--spp", "2",
        "--size", "160x120", "--poison-rate", "0.3", "--seed", "3", "--no-contact-sheet", "--quiet"]
ALL_SHARDS = ["train/000000", "train/000001", "train/000002", "train/000003", "test_clean/000000",
              "test_triggered/000000"]


def main(*args) -> int:
    from posepoison.render.cli import main as cli_main
    return cli_main([*ARGS, *args])


def cli(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "posepoison.render.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def files_bytes(root: Path) -> dict:
    """Every file's bytes (done-files included) except the manifest, compared apart (`manifest_content`)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != "manifest.json"}


def manifest(root: Path) -> dict:
    return json.loads((root / "manifest.json").read_text())


def assert_same_dataset(a: Path, b: Path):
    from posepoison.render.manifest import manifest_content
    fa, fb = files_bytes(a), files_bytes(b)
    assert fa.keys() == fb.keys(), sorted(set(fa) ^ set(fb))[:10]
    assert [k for k in fa if fa[k] != fb[k]] == []
    ma, mb = manifest(a), manifest(b)
    assert ma["complete"] and mb["complete"] and sorted(ma["shards"]) == sorted(ALL_SHARDS)
    assert manifest_content(ma) == manifest_content(mb)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """One uninterrupted single-process run."""
    out = tmp_path_factory.mktemp("ref") / "ds"
    assert main("--out", str(out)) == 0
    return out


@pytest.mark.slow
def test_one_and_two_workers_give_identical_bytes(reference, tmp_path):
    # 2 spawned workers, each replaced after 5 frames: frames of one shard come from several processes
    assert main("--out", str(tmp_path / "w2"), "--workers", "2", "--max-frames-per-worker", "5") == 0
    assert_same_dataset(reference, tmp_path / "w2")
    run = manifest(tmp_path / "w2")["run"]
    assert run["workers"] == 2 and run["frames_rendered"] == 14 and run["frames_skipped"] == 0


def run_until_fault(fault: str, out: Path, *args) -> None:
    """Run the CLI with $POSEPOISON_FAULT set: the process ends abruptly (os._exit) at that exact point."""
    from posepoison.core.bop import FAULT_ENV, FAULT_EXIT
    p = cli(*ARGS, "--out", str(out), *args, env={**os.environ, FAULT_ENV: fault}, start_new_session=True)
    try:
        _, err = p.communicate(timeout=300)  # its workers end by themselves once the coordinator is gone
    finally:
        try:
            os.killpg(p.pid, signal.SIGKILL)  # whatever is left of the group, as a batch scheduler would
        except ProcessLookupError:
            pass
        p.wait()
    assert p.returncode == FAULT_EXIT, (p.returncode, err)
    assert not manifest(out)["complete"]


def resume_and_compare(reference: Path, out: Path) -> dict:
    r = subprocess.run([sys.executable, "-m", "posepoison.render.cli", *ARGS, "--out", str(out), "--resume"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert_same_dataset(reference, out)
    assert not list(out.rglob(".*.tmp*"))
    return manifest(out)["run"]


@pytest.mark.slow
def test_run_killed_after_three_frames_resumes_to_identical_bytes(reference, tmp_path):
    out = tmp_path / "killed"
    run_until_fault("after_frames:3", out, "--workers", "2")  # the coordinator dies on its 3rd finished frame
    done = len(list(out.glob("*/*/.frames/*.json"))) + sum(json.loads(p.read_text())["frames"]
                                                           for p in out.glob(".done/*.json"))
    assert done >= 3
    run = resume_and_compare(reference, out)
    assert run["frames_skipped"] == done and run["frames_rendered"] + run["frames_skipped"] == 14


def test_run_killed_between_a_temporary_file_and_its_rename_resumes_to_identical_bytes(reference, tmp_path):
    out = tmp_path / "killed"
    # atomic writes: models/ and models_eval/, camera.json, then frame 0's files and its record; the next is frame 1's
    before_frames = len([p for d in ("models", "models_eval") for p in (reference / d).iterdir()]) + 1
    frame0 = len(json.loads((reference / "train" / "000000" / "scene_sha256.json").read_text())["frames"]["0"]) + 1
    run_until_fault(f"between_tmp_and_rename:{before_frames + frame0 + 1}", out)
    assert len(list(out.rglob(".*.tmp"))) == 1  # the temporary file it was about to rename
    assert len(list(out.glob("train/000000/.frames/*.json"))) == 1
    run = resume_and_compare(reference, out)
    assert run["frames_skipped"] == 1 and run["frames_rendered"] == 13


def test_changed_setting_is_refused_but_layout_options_are_not(reference, capsys):
    before = files_bytes(reference)
    assert main("--out", str(reference), "--frames-per-shard", "4") == 2
    err = capsys.readouterr().err
    assert "holds a different dataset" in err and "frames_per_shard" in err
    # workers, threads, shard selection do not change the content: accepted, nothing rendered again
    man = (reference / "manifest.json").read_bytes()
    assert main("--out", str(reference), "--workers", "2", "--threads", "1", "--shard-range", "1:3") == 0
    assert (reference / "manifest.json").read_bytes() == man  # a finished dataset left as it is
    assert files_bytes(reference) == before


@pytest.mark.slow
def test_ray_backend_equals_local(reference, tmp_path):
    pytest.importorskip("ray", reason="ray is not installed (pip install 'posepoison[ray]')")
    assert main("--out", str(tmp_path / "ray"), "--backend", "ray", "--workers", "2") == 0
    assert_same_dataset(reference, tmp_path / "ray")


def test_missing_ray_is_a_clear_error(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    assert main("--out", str(tmp_path / "noray"), "--backend", "ray") == 2
    assert "posepoison[ray]" in capsys.readouterr().err


def test_shard_ranges_compose_and_verify(reference, tmp_path):
    out = tmp_path / "parts"
    procs = [cli(*ARGS, "--out", str(out), "--shard-range", r) for r in ("0:3", "3:")]  # concurrently
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    v = subprocess.run([sys.executable, "-m", "posepoison.render.cli", "verify", str(out)], capture_output=True,
                       text=True, timeout=120)
    assert v.returncode == 0, v.stderr
    assert "complete, 6 shard(s), 14 frames" in v.stdout
    assert_same_dataset(reference, out)


def test_verify_names_missing_and_damaged_shards(tmp_path, capsys):
    from posepoison.render.batch import verify_main
    out = tmp_path / "partial"
    assert main("--out", str(out), "--shard", "0/2") == 0  # global shards 0, 2, 4
    assert not manifest(out)["complete"]
    assert verify_main([str(out)]) == 1
    err = capsys.readouterr().err
    assert "missing 3 shard(s): train/000001 train/000003 test_triggered/000000" in err
    png = out / "train" / "000002" / "rgb" / "000000.png"
    png.write_bytes(png.read_bytes() + b"\0")
    assert verify_main([str(out)]) == 1
    assert "damaged: train/000002 frame 0: rgb/000000.png differs from its recorded sha256" in capsys.readouterr().err
    assert not manifest(out)["complete"]


def test_shard_selection_parsing():
    from posepoison.render.batch import parse_shard_mod, parse_shard_range
    assert parse_shard_range("2:", 6) == range(2, 6) and parse_shard_range(":9", 6) == range(0, 6)
    assert parse_shard_mod("1/3") == (1, 3)
    for bad, fn in (("3", parse_shard_range), ("4:2", parse_shard_range), ("3/3", parse_shard_mod),
                    ("a/b", parse_shard_mod)):
        with pytest.raises(ValueError, match="--shard"):
            fn(bad, 6) if fn is parse_shard_range else fn(bad)
