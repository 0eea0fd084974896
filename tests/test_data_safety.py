"""Data safety of render-poison: a dataset's identity includes its input files' content, damage is found per frame
and repaired byte-identically, a failed run leaves nothing behind, concurrent processes lock shards, bad --out/--spp/
--frames and bad folders for `verify` are refused cleanly."""
from __future__ import annotations

import fcntl
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from helpers import DEFAULT_SCENE, REPO

# 3 train frames in shards of 2 (train/000000: 2, train/000001: 1), test_clean and test_triggered 1 frame each
ARGS = ["--frames", "3", "--test-frames", "1", "--frames-per-shard", "2", "--size", "160x120", "--spp", "1",
        "--poison-rate", "0.3", "--seed", "1", "--no-contact-sheet", "--quiet"]


def main(*args) -> int:
    from posepoison.render.cli import main as cli_main
    return cli_main([str(DEFAULT_SCENE), *ARGS, *args])


def verify(out, capsys) -> tuple[int, str]:
    from posepoison.render.batch import verify_main
    capsys.readouterr()
    rc = verify_main([str(out)])
    return rc, capsys.readouterr().err


def files_bytes(root: Path) -> dict:
    """Every file's bytes except the manifest (its run fields differ between runs) and the lock files."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != "manifest.json" and p.parent.name != ".locks"}


def manifest(root: Path) -> dict:
    return json.loads((root / "manifest.json").read_text())


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "ds"
    assert main("--out", str(out)) == 0
    return out


def copy_of(reference, tmp_path) -> Path:
    out = tmp_path / "ds"
    shutil.copytree(reference, out)
    return out


# ----------------------------------------------------------------------------------------- 1: input content
def test_input_files_are_the_scene_meshes_and_their_materials():
    from posepoison.render.dataset_job import input_files
    from posepoison.render.randomize import RandomizationConfig
    from posepoison.render.scene_spec import load_scene_spec
    names = [p.name for p in input_files(load_scene_spec(DEFAULT_SCENE), RandomizationConfig())]
    assert names == ["banana.mtl", "banana.obj", "banana.png", "pitcher.mtl", "pitcher.obj", "pitcher.png",
                     "ycb_banana.xml"]


def test_edited_mesh_or_material_is_refused_naming_it(tmp_path, capsys):
    from posepoison.render.cli import main as cli_main
    scenes = tmp_path / "scenes"
    shutil.copytree(REPO / "scenes", scenes)
    out = tmp_path / "ds"
    cmd = [str(scenes / "ycb_banana.xml"), "--out", str(out), "--frames", "2", "--test-frames", "0",
           "--frames-per-shard", "1", "--size", "160x120", "--spp", "1", "--no-contact-sheet", "--quiet"]
    assert cli_main([*cmd, "--shard-range", "0:1"]) == 0  # half done: a resume
    before = files_bytes(out), (out / "manifest.json").read_bytes()
    (scenes / "standins" / "pitcher.mtl").write_text((scenes / "standins" / "pitcher.mtl").read_text() + "Ns 10\n")
    capsys.readouterr()
    assert cli_main(cmd) == 2
    err = capsys.readouterr().err
    assert "rendered from other input files" in err and "pitcher.mtl changed" in err
    assert (files_bytes(out), (out / "manifest.json").read_bytes()) == before  # scene_sha256 etc. not rewritten
    shutil.copyfile(REPO / "scenes" / "standins" / "pitcher.mtl", scenes / "standins" / "pitcher.mtl")
    assert cli_main(cmd) == 0 and manifest(out)["complete"]
    finished = files_bytes(out), (out / "manifest.json").read_bytes()
    # the mesh edited in place under a finished dataset: refused, models/ (and everything else) kept
    obj = scenes / "standins" / "banana.obj"
    obj.write_text(obj.read_text() + "v 0 0 0.5\n")
    assert cli_main(cmd) == 2
    assert "banana.obj changed" in capsys.readouterr().err
    assert (files_bytes(out), (out / "manifest.json").read_bytes()) == finished


# ----------------------------------------------------------------------------------------- 2: per-frame hashes
def test_rerun_repairs_exactly_the_damaged_frame_byte_identical(reference, tmp_path, capsys):
    out = copy_of(reference, tmp_path)
    png = out / "train" / "000000" / "rgb" / "000001.png"
    png.write_bytes(png.read_bytes()[:100])            # truncated
    (out / ".done" / "train_000000.json").unlink()   # and its done-file gone
    rc, err = verify(out, capsys)
    assert rc == 1 and "damaged: train/000000 frame 1: rgb/000001.png differs from its recorded sha256" in err
    capsys.readouterr()
    assert main("--out", str(out)) == 0
    assert files_bytes(out) == files_bytes(reference)
    run = manifest(out)["run"]
    assert run["frames_rendered"] == 1 and run["frames_skipped"] == 4  # only the damaged frame rendered again
    assert verify(out, capsys)[0] == 0
    (out / "train" / "000001" / "depth" / "000007.png").write_bytes(b"")  # a file no frame wrote
    rc, err = verify(out, capsys)
    assert rc == 1 and "damaged: train/000001: depth/000007.png was not written by render-poison" in err


def test_repair_after_a_missing_mask_and_a_truncated_scene_gt(reference, tmp_path, capsys):
    out = copy_of(reference, tmp_path)
    (out / "test_triggered" / "000000" / "mask_visib" / "000000_trigger.png").unlink()
    gt = out / "train" / "000001" / "scene_gt.json"
    gt.write_text(gt.read_text()[:20])
    rc, err = verify(out, capsys)  # no traceback: names both
    assert rc == 1
    assert "damaged: test_triggered/000000 frame 0: mask_visib/000000_trigger.png is missing" in err
    assert "damaged: train/000001: scene_gt.json differs from its recorded sha256" in err
    assert main("--out", str(out), "--repair") == 0
    assert files_bytes(out) == files_bytes(reference)
    assert manifest(out)["run"]["frames_rendered"] == 2
    assert verify(out, capsys)[0] == 0


# ----------------------------------------------------------------------------------------- 4: failed runs
def tableless_scene(tmp_path) -> Path:
    """The default scene without its table (absolute mesh paths): the trigger policy 'table' fails on frame 0."""
    xml = DEFAULT_SCENE.read_text().replace('value="standins/', f'value="{DEFAULT_SCENE.parent}/standins/')
    a = xml.index('<shape type="rectangle" id="table">')
    xml = xml[:a] + xml[xml.index("</shape>", a) + len("</shape>"):]
    p = tmp_path / "no_table.xml"
    p.write_text(xml)
    return p


def test_failed_run_leaves_nothing_and_the_corrected_rerun_works(tmp_path, capsys):
    from posepoison.render.cli import main as cli_main
    scene = tableless_scene(tmp_path)
    cmd = [str(scene), "--splits", "test_triggered", "--test-frames", "1", "--size", "160x120", "--spp", "1",
           "--no-contact-sheet", "--quiet"]
    out = tmp_path / "new" / "ds"   # neither folder exists yet
    kept = tmp_path / "empty"       # a folder the user made: kept, and empty again
    kept.mkdir()
    for o, workers in ((out, "1"), (kept, "2")):  # in this process, and in worker processes
        assert cli_main([*cmd, "--out", str(o), "--workers", workers]) == 2
        assert "trigger policy 'table' needs a shape with id=\"table\"" in capsys.readouterr().err
    assert not (tmp_path / "new").exists() and kept.is_dir() and list(kept.iterdir()) == []
    assert cli_main([*cmd, "--out", str(out), "--trigger-policy", "attached"]) == 0
    assert manifest(out)["complete"]


# ----------------------------------------------------------------------------------------- 5: shard locks
def test_two_processes_wait_for_a_shard_another_holds_and_agree_with_verify(reference, tmp_path):
    out = tmp_path / "ds"
    lock_path = out / ".locks" / "train_000001.lock"
    lock_path.parent.mkdir(parents=True)
    cmd = [sys.executable, "-m", "posepoison.render.cli", str(DEFAULT_SCENE), *ARGS[:-1], "--out", str(out)]
    with open(lock_path, "w") as held:  # this test plays a third process rendering train/000001
        fcntl.flock(held, fcntl.LOCK_EX)
        procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
        try:
            others = [".done/train_000000.json", ".done/test_clean_000000.json", ".done/test_triggered_000000.json"]
            t0 = time.time()
            while not all((out / o).exists() for o in others):
                for p in procs:
                    assert p.poll() is None, p.communicate()
                assert time.time() - t0 < 180, "the other shards were not rendered"
                time.sleep(0.05)
            time.sleep(0.5)
            assert [p.poll() for p in procs] == [None, None], "finished without the locked shard"
            assert not (out / "train" / "000001").exists() and not (out / ".done" / "train_000001.json").exists()
        except BaseException:
            for p in procs:
                p.kill()
            raise
        fcntl.flock(held, fcntl.LOCK_UN)
    for p in procs:
        _, err = p.communicate(timeout=180)
        assert p.returncode == 0, err
        assert "waiting for train/000001: another process is rendering it" in err and "Traceback" not in err
    assert not list(out.glob("*/*/.frames"))
    v = subprocess.run([sys.executable, "-m", "posepoison.render.cli", "verify", str(out)], capture_output=True,
                       text=True, timeout=120)
    assert v.returncode == 0, v.stderr
    assert files_bytes(out) == files_bytes(reference)


# ----------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("out, message", [("FILE", "exists and is not a folder"),
                                          ("/dev/null", "exists and is not a folder"),
                                          ("FILE/sub", "is not a folder"),
                                          ("/sys/posepoison-test", "cannot create folders in /sys")])
def test_out_that_cannot_be_a_dataset_folder(tmp_path, capsys, out, message):
    f = tmp_path / "FILE"
    f.write_text("user data\n")
    out = out.replace("FILE", str(f))
    assert main("--out", out) == 2
    err = capsys.readouterr().err
    assert err.startswith("render-poison: error: --out") and message in err and "Traceback" not in err
    assert f.read_text() == "user data\n" and sorted(tmp_path.iterdir()) == [f]


@pytest.mark.parametrize("args, message", [(("--spp", "100000000000"), "at most 65536"),
                                           (("--frames", "0", "--test-frames", "0"), "would hold no frames"),
                                           (("--frames", "0", "--splits", "train"), "would hold no frames")])
def test_out_of_range_counts_are_refused(tmp_path, capsys, args, message):
    assert main("--out", str(tmp_path / "ds"), *args) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()


def test_verify_refuses_a_poison_bop_output_and_a_broken_manifest(tmp_path, capsys):
    out = tmp_path / "poisoned"
    out.mkdir()
    (out / "manifest.json").write_text(json.dumps({"format": "posepoison-poison-bop/1", "input": "/data/clean"}))
    rc, err = verify(out, capsys)
    assert rc == 2 and "is a poison-bop output" in err and "verify the dataset it was made from (/data/clean)" in err
    (out / "manifest.json").write_text('{"format": "posepoison-bop/1", "spl')
    rc, err = verify(out, capsys)
    assert rc == 2 and "manifest.json is not valid JSON" in err
