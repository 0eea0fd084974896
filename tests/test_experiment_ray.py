"""run-experiment --backend ray: one Ray task per (scene, seed), the same numbers as the local backend."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from helpers import REPO

pytest.importorskip("ray")


def _config(tmp_path: Path) -> Path:
    text = (REPO / "eval" / "configs" / "tiny.toml").read_text()
    text = text.replace("seeds = [0]", "seeds = [0, 1]").replace('xml = "scenes/ycb_banana.xml"',
                                                                  f'xml = "{REPO}/scenes/ycb_banana.xml"\ndefence = false')
    p = tmp_path / "tiny2.toml"
    p.write_text(text)
    return p


def _results(out: Path) -> dict:
    """Every prediction CSV without its time column and every evaluation's numbers (paths, which name the folder,
    left out)."""
    res = {}
    for p in sorted((out / "runs").rglob("*")):
        rel = p.relative_to(out).as_posix()
        if p.suffix == ".csv":  # BOP results: scene_id,im_id,obj_id,score,R,t,time
            res[rel] = [line.rsplit(",", 1)[0] for line in p.read_text().splitlines()]
        elif p.name.startswith("eval_") and p.suffix == ".json":
            d = json.loads(p.read_text())
            res[rel] = {k: v for k, v in d.items() if k not in ("models", "models_dir", "pred", "split")}
    return res


@pytest.mark.slow
def test_ray_backend_runs_units_as_tasks_with_the_local_numbers(tmp_path):
    from posepoison.eval.experiment import main
    cfg = _config(tmp_path)
    assert main([str(cfg), "--out", str(tmp_path / "local"), "--quiet"]) == 0
    assert main([str(cfg), "--out", str(tmp_path / "ray"), "--quiet", "--backend", "ray"]) == 0
    local, ray = _results(tmp_path / "local"), _results(tmp_path / "ray")
    assert len(local) == 2 * 2 * 4 and local.keys() == ray.keys()  # 2 seeds x 2 rates x (2 CSVs + 2 evaluations)
    assert all(local[k] == ray[k] for k in local)
    log = (tmp_path / "ray" / "log.txt").read_text()
    assert "ray: 2 unit(s) submitted" in log and log.count("finished (") == 2
    assert (tmp_path / "ray" / "report" / "results.md").exists()
    # a rerun on Ray resumes: every step skipped
    assert main([str(cfg), "--out", str(tmp_path / "ray"), "--quiet", "--backend", "ray"]) == 0
    assert "0 steps run" in (tmp_path / "ray" / "log.txt").read_text().splitlines()[-1]
