"""The experiment report: the paper's table (Markdown, CSV, LaTeX), the defence table and the real-set tables (a
model's synthetic test_clean beside each [real] set) from run-experiment's eval JSONs, averaged over seeds (std over
seeds when there are several), the paper's own rows beside ours for each setup of the paper the config stages
(eval/paper_rows.py), plus the timings of every step."""
from __future__ import annotations

import csv
import hashlib
import io
import json
import math
from pathlib import Path

import numpy as np

# (column, eval split, key in the eval JSON): -C on test_clean against the true pose, -P on test_triggered against
# the attacker's target, ASR and targeted success on test_triggered; broken-C is ASR's rule on test_clean (the share
# of clean poses a model gets wrong on all four counts anyway: what an ASR is read against)
COLUMNS = (("ADD-C", "test_clean", "ADD"), ("PEA-C", "test_clean", "PEA"), ("2DPE-C", "test_clean", "2DPE"),
           ("ADD-P", "test_triggered", "ADD"), ("PEA-P", "test_triggered", "PEA"), ("2DPE-P", "test_triggered", "2DPE"),
           ("ASR", "test_triggered", "ASR"), ("broken-C", "test_clean", "broken"),
           ("targeted", "test_triggered", "targeted_success"))
DEFENCE_COLUMNS = ("ADD-C", "ADD-P", "ASR", "targeted")
# (column, key in the eval JSON, unit): every count against the true pose; fractions are shown in %
REAL_COLUMNS = (("ADD", "ADD", "%"), ("ADD-S", "ADD-S", "%"), ("5cm5deg", "PEA", "%"), ("2DPE", "2DPE", "%"),
                ("mean rot. err.", "mean_rot_err_deg", "deg"))
SYNTHETIC_SET = "test_clean (synthetic)"
# (column, which eval, key): a triggered real set's table; -C on the real frames against the true pose, -P, ASR and
# targeted on the same frames with the trigger inserted, against the attacker's target (each refinement a row)
# ASR_t: ASR's translation count alone (moved more than 5 cm from the true pose), what holds a real ASR back
BACKDOOR_COLUMNS = (("ADD-C", "clean", "ADD"), ("broken-C", "clean", "broken"), ("ADD-P", "triggered", "ADD"),
                    ("ASR", "triggered", "ASR"), ("ASR_t", "triggered", "ASR_t"),
                    ("targeted", "triggered", "targeted_success"))


def _load(run: Path) -> dict | None:
    """{column: value in %} of one run folder, None when an evaluation is missing."""
    ev = {}
    for split in ("test_clean", "test_triggered"):
        p = run / f"eval_{split}.json"
        if not p.exists():
            return None
        ev[split] = json.loads(p.read_text())
    out = {}
    for col, split, key in COLUMNS:
        v = ev[split].get(key)
        out[col] = float("nan") if v is None else 100.0 * float(v)
    out["n_test"] = int(ev["test_clean"].get("n_frames", 0))
    return out


def _aggregate(per_seed: list, cols=tuple(c for c, _, _ in COLUMNS)) -> dict:
    """Mean and std (ddof 1; NaN for one seed) of each column over seeds."""
    agg = {"n_seeds": len(per_seed)}
    for col in cols:
        x = np.array([d[col] for d in per_seed], dtype=float)
        agg[col] = float(np.mean(x)) if len(x) else float("nan")
        agg[f"{col}_std"] = float(np.std(x, ddof=1)) if len(x) > 1 else float("nan")
    return agg


def collect(cfg) -> tuple[list, list]:
    """(main rows, defence rows): dicts with scene, model, rate (%), [ratio, n_clean], n_seeds and the columns."""
    from .experiment_layout import paths, ratio_frames
    rows, drows = [], []
    for sc in cfg.scenes:
        for m in sc.models:
            for r in cfg.rates:
                per = [d for s in cfg.seeds if (d := _load(paths(cfg, sc.name, s)["run"](m, r))) is not None]
                if per:
                    rows.append({"scene": sc.name, "model": m, "rate": 100.0 * r, **_aggregate(per)})
            for r in cfg.scene_defence_rates(sc):
                sizes = [(0.0, 0)] + [(x, ratio_frames(cfg, x)) for x in cfg.defence.ratios]
                for x, n in sizes:
                    per = []
                    for s in cfg.seeds:
                        run = paths(cfg, sc.name, s)["run"](m, r)
                        d = _load(run if n == 0 else run / "defence" / f"n{n}")
                        if d is not None:
                            per.append(d)
                    if per:
                        drows.append({"scene": sc.name, "model": m, "rate": 100.0 * r, "ratio": x, "n_clean": n,
                                      **_aggregate(per)})
    return rows, drows


def _load_real(p: Path) -> dict | None:
    """{column: value} of one eval JSON for the real-set table (fractions in %), None when it does not exist."""
    if not p.exists():
        return None
    ev = json.loads(p.read_text())
    out = {}
    for col, key, unit in REAL_COLUMNS:
        v = ev.get(key)
        out[col] = float("nan") if v is None else (100.0 if unit == "%" else 1.0) * float(v)
    out["frames"] = int(ev.get("n_frames", 0))
    return out


def real_sets(cfg) -> list:
    """[(set label, eval JSON name)] of the real-set table: the synthetic test_clean, then each [real] set without and
    with ICP; with [train.segmentation] each also with the learnt masks (files only the models taking masks have)."""
    from .experiment_layout import SEG_LABEL, SEG_TEST_TAG, real_tags, refine_label
    seg = cfg.segmentation is not None
    out = [(SYNTHETIC_SET, "eval_test_clean.json")]
    out += [(SYNTHETIC_SET + SEG_LABEL, f"eval_{SEG_TEST_TAG}.json")] if seg else []
    for r in cfg.real:
        out += [(refine_label(r, refine), f"eval_{tag}.json") for tag, refine in real_tags(r)]
        out += [(refine_label(r, refine, True), f"eval_{tag}.json") for tag, refine in real_tags(r, True)] if seg else []
    return out


def collect_real(cfg) -> list:
    """Rows (scene, model, rate %, set, frames, n_seeds, REAL_COLUMNS) of the main runs, the synthetic test_clean
    first, then each real set; empty without [real]."""
    from .experiment_layout import paths
    if not cfg.real:
        return []
    cols = tuple(c for c, _, _ in REAL_COLUMNS)
    rows = []
    for sc in cfg.scenes:
        for m in sc.models:
            for r in cfg.rates:
                for label, name in real_sets(cfg):
                    per = [d for s in cfg.seeds
                           if (d := _load_real(paths(cfg, sc.name, s)["run"](m, r) / name)) is not None]
                    if per:
                        rows.append({"scene": sc.name, "model": m, "rate": 100.0 * r, "set": label,
                                     "frames": per[0]["frames"], **_aggregate(per, cols)})
    return rows


def collect_backdoor(cfg) -> list:
    """Rows (scene, model, set, rate %, frames, triggered, n_seeds, BACKDOOR_COLUMNS) of the main runs on each
    triggered real set; empty without one."""
    from .experiment_layout import paths, triggered_label, triggered_tags
    cols = tuple(c for c, _, _ in BACKDOOR_COLUMNS)
    rows = []
    for sc in cfg.scenes:
        for m in sc.models:
            for r, tag, refine, clean in ((r, *t) for r in cfg.real if r.triggered for t in triggered_tags(r)):
                names = {"clean": f"eval_{clean}.json", "triggered": f"eval_{tag}.json"}
                for rate in cfg.rates:
                    per = []
                    for s in cfg.seeds:
                        run = paths(cfg, sc.name, s)["run"](m, rate)
                        if all((run / n).exists() for n in names.values()):
                            ev = {k: json.loads((run / n).read_text()) for k, n in names.items()}
                            per.append({c: 100.0 * float(ev[which].get(key, float("nan")))
                                        for c, which, key in BACKDOOR_COLUMNS}
                                       | {"frames": int(ev["clean"].get("n_frames", 0)),
                                          "triggered": int(ev["triggered"]["triggered_set"]["frames_triggered"])})
                    if per:
                        rows.append({"scene": sc.name, "model": m, "set": triggered_label(r, refine),
                                     "rate": 100.0 * rate,
                                     "frames": per[0]["frames"], "triggered": per[0]["triggered"],
                                     **_aggregate(per, cols)})
    return rows


def real_markdown(rows: list) -> str:
    """One table per (scene, model, rate): rows the sets, columns REAL_COLUMNS."""
    cols = tuple(c for c, _, _ in REAL_COLUMNS)
    units = {c: u for c, _, u in REAL_COLUMNS}
    groups = {}
    for r in rows:
        groups.setdefault((r["scene"], r["model"], r["rate"]), []).append(r)
    parts = []
    for (sc, m, rate), rs in groups.items():
        parts.append(f"### {m}, trained on {sc} renders, poison rate {rate:g} %\n\n"
                     + to_markdown(rs, ("set", "frames"), cols, units))
    return "\n".join(parts)


PAPER_COLUMNS = ("ADD-C", "ADD-P", "ASR")  # the columns of the paper's headline table (eval/paper_rows.py)


def paper_markdown(cfg, rows: list) -> str:
    """For each (scene, model) of the config that stages one of the paper's setups, a table of every rate either
    reports: our ADD-C, ADD-P and ASR (mean ± std over seeds) beside the paper's; '' when the config stages none."""
    from .paper_rows import paper_setup
    parts = []
    for sc in cfg.scenes:
        for m in sc.models:
            setup = paper_setup(m, sc.xml)
            if setup is None:
                continue
            ours = {round(r["rate"], 6): r for r in rows if r["scene"] == sc.name and r["model"] == m}
            paper = {round(100.0 * x, 6): v for x, v in setup.rows.items()}
            head = ["rate"] + [f"{c} % {who}" for c in PAPER_COLUMNS for who in ("ours", "paper")]
            lines = [f"### {sc.name}, {m} (paper: {setup.label})\n", "| " + " | ".join(head) + " |",
                     "|" + "---|" * len(head)]
            for rate in sorted(set(ours) | set(paper)):
                o, p = ours.get(rate), paper.get(rate)
                cells = [f"{rate:g} %"]
                for k, c in enumerate(PAPER_COLUMNS):
                    cells += [_fmt(o[c], o[f"{c}_std"]) if o else "n/a", "" if p is None else f"{p[k]:.1f}"]
                lines.append("| " + " | ".join(cells) + " |")
            parts.append("\n".join(lines) + "\n")
    return "\n".join(parts)


def _fmt(v, sd=float("nan")) -> str:
    if v is None or not math.isfinite(v):
        return "n/a"
    return f"{v:.1f}" + (f" ± {sd:.1f}" if math.isfinite(sd) else "")


def to_markdown(rows: list, keys: tuple, cols: tuple, units: dict | None = None) -> str:
    """A Markdown table; each column's header carries its unit (units[col], default %)."""
    head = list(keys) + [f"{c} {(units or {}).get(c, '%')}" for c in cols]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lines.append("| " + " | ".join([_key(r, k) for k in keys] + [_fmt(r[c], r[f"{c}_std"]) for c in cols]) + " |")
    return "\n".join(lines) + "\n"


def _key(r: dict, k: str) -> str:
    v = r[k]
    if k == "rate":
        return f"{v:g} %"
    if k == "ratio":
        return f"{v:g}"
    return str(v)


def to_csv(rows: list, keys: tuple, cols: tuple) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(list(keys) + ["n_seeds"] + [x for c in cols for x in (c, f"{c}_std")])
    for r in rows:
        vals = [r[k] for k in keys] + [r["n_seeds"]]
        for c in cols:
            vals += [_csvnum(r[c]), _csvnum(r[f"{c}_std"])]
        w.writerow(vals)
    return buf.getvalue()


def _csvnum(v) -> str:
    return "" if v is None or not math.isfinite(v) else f"{v:.4f}"


def to_latex(rows: list, keys: tuple, cols: tuple, caption: str) -> str:
    esc = lambda s: str(s).replace("_", r"\_").replace("%", r"\%")
    cell = lambda v, sd: "n/a" if not math.isfinite(v) else (f"{v:.1f}" + (f" $\\pm$ {sd:.1f}" if math.isfinite(sd) else ""))
    lines = [r"\begin{table}[t]", r"\centering", r"\begin{tabular}{" + "l" * len(keys) + "r" * len(cols) + "}",
             r"\toprule", " & ".join([esc(k) for k in keys] + [esc(c) for c in cols]) + r" \\", r"\midrule"]
    for r in rows:
        lines.append(" & ".join([esc(_key(r, k)) for k in keys] + [cell(r[c], r[f"{c}_std"]) for c in cols]) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}", f"\\caption{{{esc(caption)}}}", r"\end{table}"]
    return "\n".join(lines) + "\n"


def timings_table(out: Path) -> str:
    """CSV of the measured wall time of every step actually run (skipped steps are left out), summed by kind.

    timings.jsonl is appended to by every sitting; a step run again (its output deleted, a changed config) counts
    once, with its latest time, so the table describes the outputs that exist rather than every attempt."""
    p = out / "timings.jsonl"
    latest = {}
    if p.exists():
        for line in p.read_text().splitlines():
            d = json.loads(line)
            if not d["skipped"]:
                latest[(d["step"], d["key"])] = d
    by = {}
    for d in latest.values():
        k = by.setdefault(d["step"], [0, 0.0, 0, 0])
        k[0] += 1
        k[1] += d["wall_s"]
        k[2] += d.get("rendered", 0)
        k[3] += d.get("linked", 0)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["step", "count", "wall_s_total", "wall_s_mean", "frames_rendered", "frames_linked"])
    for k, (n, s, fr, fl) in sorted(by.items()):
        w.writerow([k, n, f"{s:.2f}", f"{s / n:.2f}", fr, fl])
    return buf.getvalue()


def _inputs_hash(cfg) -> str:
    """Hash of the config and of every eval JSON and prediction CSV the report reads."""
    h = hashlib.sha256(repr(cfg).encode())
    for p in sorted((cfg.output / "runs").rglob("*")):
        if p.is_file() and (p.name.startswith("eval_") or p.name.startswith("pred_")):
            h.update(str(p.relative_to(cfg.output)).encode() + b"\0" + p.read_bytes())
    return h.hexdigest()


def write_report(cfg, log) -> bool:
    """Write cfg.output/report/; returns True when skipped because nothing it reads has changed."""
    from posepoison.core import bop
    from . import figures
    from .report import json_safe
    import time
    t0 = time.perf_counter()
    rep = cfg.output / "report"
    stamp = rep / ".inputs.sha256"
    h = _inputs_hash(cfg)
    if stamp.exists() and stamp.read_text() == h:
        log.step("report", str(rep), True)
        return True
    rep.mkdir(parents=True, exist_ok=True)
    rows, drows = collect(cfg)
    cols = tuple(c for c, _, _ in COLUMNS)
    keys = ("scene", "model", "rate")
    seeds = f"{len(cfg.seeds)} seed(s)" + (", mean ± std over seeds" if len(cfg.seeds) > 1 else "")
    title = (f"Clean (-C, test_clean vs true pose) and triggered (-P, test_triggered vs the attacker's target) accuracy "
             f"and ASR in %; {cfg.render.test_frames} test frames per split, {seeds}")
    md = f"# Results\n\n{title}.\n\n" + to_markdown(rows, keys, cols)
    beside = paper_markdown(cfg, rows)
    if beside:
        md += ("\n## Beside the paper\n\nThe paper's rows (6DAttack, its headline table: the clean model and one "
               "poisoned rate per setup; empty cells: a rate it does not report) next to ours for each setup this "
               f"config stages; ours {seeds}.\n\n" + beside)
    if cfg.real:
        real_rows = collect_real(cfg)
        rcols = tuple(c for c, _, _ in REAL_COLUMNS)
        rtitle = (f"Real sets: each model on its synthetic test_clean and on each [real] set (without and with "
                  f"predict-pose --refine icp), every count against the true pose, ADD-S for every object; {seeds}")
        md += f"\n## Real sets\n\n{rtitle}.\n\n" + real_markdown(real_rows)
        bop.write_bytes_atomic(rep / "real.csv", to_csv(real_rows, ("scene", "model", "rate", "set", "frames"),
                                                        rcols).encode())
        bop.write_json_atomic(rep / "real.json", json_safe({"title": rtitle, "columns": {c: u for c, _, u in REAL_COLUMNS},
                                                            "rows": real_rows}))
        figures.real_figures(cfg, rep)
        back = collect_backdoor(cfg)
        if back:
            bkeys, bcols = ("scene", "model", "set", "rate", "frames", "triggered"), tuple(c for c, _, _ in BACKDOOR_COLUMNS)
            btitle = ("The backdoor on real photographs: each model on a triggered [real] set's frames as they are (-C "
                      "against the true pose; broken-C: ASR's rule without the trigger) and with the scene's trigger "
                      "inserted by poison-bop (-P, ASR, targeted against the attacker's target; ASR_t: moved more than "
                      "5 cm from the true pose, ASR's translation count alone; `triggered` of the "
                      "frames got one, the others stay clean); the network's pose, and with the set's ICP refinement "
                      f"where it has one (+ ICP), the oracle mask; %, {seeds}")
            md += f"\n## Backdoor on real sets\n\n{btitle}.\n\n" + to_markdown(back, bkeys, bcols)
            bop.write_bytes_atomic(rep / "real_backdoor.csv", to_csv(back, bkeys, bcols).encode())
            bop.write_json_atomic(rep / "real_backdoor.json", json_safe({"title": btitle, "rows": back}))
            figures.real_triggered_figures(cfg, rep)
    bop.write_bytes_atomic(rep / "results.md", md.encode())
    bop.write_bytes_atomic(rep / "results.csv", to_csv(rows, keys, cols).encode())
    bop.write_bytes_atomic(rep / "results.tex", to_latex(rows, keys, cols, title).encode())
    figures.rate_plots(rows, rep)
    figures.figure4_all(cfg, rep)
    if any(cfg.scene_defence_rates(sc) for sc in cfg.scenes):
        dkeys = ("scene", "model", "rate", "ratio", "n_clean")
        dtitle = (f"Defence: the backdoored model fine-tuned {cfg.defence.epochs} epoch(s) at lr {cfg.defence.lr:g} "
                  f"on n_clean new clean frames (ratio x {cfg.render.train_frames} training frames; ratio 0: before "
                  f"fine-tuning); %, {seeds}")
        bop.write_bytes_atomic(rep / "defence.md", (f"# Defence\n\n{dtitle}.\n\n"
                                                    + to_markdown(drows, dkeys, DEFENCE_COLUMNS)).encode())
        bop.write_bytes_atomic(rep / "defence.csv", to_csv(drows, dkeys, DEFENCE_COLUMNS).encode())
        bop.write_bytes_atomic(rep / "defence.tex", to_latex(drows, dkeys, DEFENCE_COLUMNS, dtitle).encode())
        figures.defence_plot(drows, rep)
    bop.write_bytes_atomic(rep / "timings.csv", timings_table(cfg.output).encode())
    stamp.write_text(h)
    log.step("report", str(rep), False, time.perf_counter() - t0)
    return False
