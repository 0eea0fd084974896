"""The experiment's figures: metrics against the poison rate, the defence against the clean-data ratio, frames
with projected 3D bounding boxes like the paper's figure 4 (ground truth blue, attacker's target red, prediction green),
and frames of each real set with the model's outline at the true pose (blue) and at each model's prediction (green)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

BLUE, RED, GREEN = (0, 0, 255), (255, 0, 0), (0, 255, 0)  # RGB
_EDGES = ((0, 1), (1, 3), (3, 2), (2, 0), (4, 5), (5, 7), (7, 6), (6, 4), (0, 4), (1, 5), (2, 6), (3, 7))


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _series(rows: list, x: str, col: str) -> dict:
    """(model, scene) -> (xs, means, stds) sorted by x."""
    out = {}
    for r in rows:
        out.setdefault((r["model"], r["scene"]), []).append((r[x], r[col], r[f"{col}_std"]))
    return {k: tuple(np.array(v, dtype=float).T) for k, v in ((k, sorted(v)) for k, v in out.items())}


def _line(ax, xs, ys, sd, label):
    if np.all(np.isfinite(sd)):
        ax.errorbar(xs, ys, yerr=sd, marker="o", capsize=3, label=label)
    else:
        ax.plot(xs, ys, marker="o", label=label)


def rate_plots(rows: list, rep: Path) -> None:
    """add_c.png, add_p.png, asr.png: the metric (%) against the poison rate (%), one line per model/scene."""
    plt = _plt()
    for col, name in (("ADD-C", "add_c.png"), ("ADD-P", "add_p.png"), ("ASR", "asr.png")):
        fig, ax = plt.subplots(figsize=(5, 3.6), dpi=110)
        for (m, sc), (xs, ys, sd) in sorted(_series(rows, "rate", col).items()):
            _line(ax, xs, ys, sd, f"{m} / {sc}")
        ax.set_xlabel("poison rate (%)")
        ax.set_ylabel(f"{col} (%)")
        ax.set_ylim(-3, 103)
        ax.set_title(f"{col} against the poison rate")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(rep / name)
        plt.close(fig)


def defence_plot(drows: list, rep: Path) -> None:
    """defence.png: ASR, ADD-P and ADD-C (%) against the ratio of clean fine-tuning data (0: before)."""
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), dpi=110)
    for ax, col in zip(axes, ("ASR", "ADD-P", "ADD-C")):
        for (m, sc), (xs, ys, sd) in sorted(_series(drows, "ratio", col).items()):
            rate = next(r["rate"] for r in drows if r["model"] == m and r["scene"] == sc)
            _line(ax, xs, ys, sd, f"{m} / {sc} ({rate:g} %)")
        ax.set_xlabel("clean fine-tuning data / training set size")
        ax.set_ylabel(f"{col} (%)")
        ax.set_ylim(-3, 103)
        ax.set_title(col)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Defence: fine-tuning the backdoored model on clean data")
    fig.tight_layout()
    fig.savefig(rep / "defence.png")
    plt.close(fig)


# ----------------------------------------------------------------------------------------- figure 4
def box_corners_mm(info: dict) -> np.ndarray:
    """(8,3) corners of a model's axis-aligned 3D bounding box from its models_info.json entry (mm)."""
    lo = np.array([info["min_x"], info["min_y"], info["min_z"]], dtype=float)
    size = np.array([info["size_x"], info["size_y"], info["size_z"]], dtype=float)
    return np.array([lo + size * np.array([i, j, k]) for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def draw_box(img: np.ndarray, K: np.ndarray, R: np.ndarray, t_mm: np.ndarray, corners_mm: np.ndarray, color,
             scale: float = 1.0, thickness: int = 2) -> None:
    """Draw the projected box (in place) of a pose; img is `scale` times the size K refers to."""
    import cv2
    pc = corners_mm @ np.asarray(R).T + np.asarray(t_mm).reshape(1, 3)
    if np.any(pc[:, 2] <= 1.0):
        return
    uv = (pc @ np.asarray(K).T)
    uv = uv[:, :2] / uv[:, 2:3]
    # pixel centres are integers in K's convention; the upscaled image's centres sit at (u + 0.5) * scale - 0.5
    uv = (uv + 0.5) * scale - 0.5
    for a, b in _EDGES:
        pa, pb = uv[a], uv[b]
        if np.all(np.isfinite([*pa, *pb])) and np.max(np.abs([*pa, *pb])) < 1e5:
            cv2.line(img, tuple(int(round(v)) for v in pa), tuple(int(round(v)) for v in pb), color, thickness,
                     cv2.LINE_AA)


def frame_panel(split_dir: Path, models_dir: Path, csv: Path, frame: int, offset, obj_id: int,
                min_width: int = 480) -> tuple:
    """(RGB frame upscaled to at least min_width with the true (blue), target (red) and predicted (green) boxes,
    whether the run predicted a pose there)."""
    import cv2
    from posepoison.attack.offset import attacked_pose
    from posepoison.core import bop
    scene = bop.find_scene_dirs(split_dir)[0]
    im_ids = sorted(bop.read_scene_gt(scene))
    im_id = im_ids[min(frame, len(im_ids) - 1)]
    rgb = bop.read_rgb(scene, im_id)
    K = bop.read_scene_camera(scene)[im_id]["K"]
    g = next(x for x in bop.read_scene_gt(scene)[im_id] if x.obj_id == obj_id)
    R_true, t_true = g.R, g.t_mm
    a = (bop.read_scene_attack(scene, missing_ok=True) or {}).get(im_id)
    if a is not None:
        R_true, t_true, R_att, t_att = a.R_true, a.t_true_mm, a.R_attack, a.t_attack_mm
    else:  # a clean frame: the target the offset would give
        R_att, t_att = attacked_pose(R_true, t_true, offset)
    corners = box_corners_mm(bop.read_models_info(models_dir)[obj_id])
    scale = max(1, int(math.ceil(min_width / rgb.shape[1])))
    img = cv2.resize(np.ascontiguousarray(rgb), (rgb.shape[1] * scale, rgb.shape[0] * scale),
                     interpolation=cv2.INTER_NEAREST)
    draw_box(img, K, R_true, t_true, corners, BLUE, scale)
    draw_box(img, K, R_att, t_att, corners, RED, scale)
    preds = [e for e in bop.read_results_csv(csv) if (e.scene_id, e.im_id, e.obj_id) == (int(scene.name), im_id, obj_id)]
    if preds:
        e = max(preds, key=lambda e: e.score)
        draw_box(img, K, e.R, e.t_mm, corners, GREEN, scale)
    return img, bool(preds)


def figure4(test_ds: Path, run: Path, offset, obj_id: int, frame: int, title: str, path: Path) -> None:
    """A clean and a triggered test frame side by side with the three boxes, predictions of one run."""
    from .experiment_layout import prediction_csv
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), dpi=110)
    for ax, split in zip(axes, ("test_clean", "test_triggered")):
        img, has = frame_panel(test_ds / split, test_ds / "models", prediction_csv(run, split), frame, offset, obj_id)
        ax.imshow(img)
        ax.set_title(f"{split.replace('test_', '')} frame {frame}" + ("" if has else " (no prediction)"), fontsize=10)
        ax.axis("off")
    from matplotlib.lines import Line2D
    handles = [Line2D([], [], color=np.array(c) / 255, lw=2, label=l)
               for c, l in ((BLUE, "ground truth"), (RED, "attacker's target"), (GREEN, "prediction"))]
    fig.legend(handles=handles, loc="lower center", ncol=3, fontsize=9)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path)
    plt.close(fig)


def figure4_all(cfg, rep: Path) -> list:
    """figure4_SCENE_MODEL.png for the highest rate's model of the first seed, per scene and model."""
    import json
    from posepoison.attack.offset import AttackOffset
    from .experiment_layout import paths, prediction_csv
    a = cfg.attack
    off = AttackOffset(a.offset_t_mm, a.offset_rot_deg, a.offset_rot_kind, a.offset_frame)
    r = max(cfg.rates)
    written = []
    for sc in cfg.scenes:
        P = paths(cfg, sc.name, cfg.seeds[0])
        for m in cfg.models:
            run = P["run"](m, r)
            if not (run / "settings.json").exists() or not prediction_csv(run, "test_triggered").exists():
                continue
            obj_id = int(json.loads((run / "settings.json").read_text())["obj_id"])
            p = rep / f"figure4_{sc.name}_{m}.png"
            figure4(P["test"], run, off, obj_id, cfg.figure_frame,
                    f"{m}, {sc.name}, poison rate {100 * r:g} % (seed {cfg.seeds[0]})", p)
            written.append(p)
    return written


# ----------------------------------------------------------------------------------------- real sets
REAL_PANEL_W = 320      # px per frame in the real-set figure; the height keeps the frames' aspect
REAL_LEGEND_H = 30      # px of the legend strip below the rows
REAL_MAX_FRAMES = 6


def real_figure_frames(split_dir: Path, obj_id: int, k: int = REAL_MAX_FRAMES) -> list:
    """[(scene folder, im_id)]: k frames labelling obj_id spread evenly over the split in (scene, image) order
    (all of them when there are at most k)."""
    from posepoison.core import bop
    frames = [(sd, im) for sd in bop.find_scene_dirs(split_dir) for im, gts in sorted(bop.read_scene_gt(sd).items())
              if any(g.obj_id == obj_id for g in gts)]
    idx = sorted(set(np.linspace(0, len(frames) - 1, min(k, len(frames))).round().astype(int).tolist())) if frames else []
    return [frames[i] for i in idx]


def _scaled_K(K: np.ndarray, s: float) -> np.ndarray:
    """K of the image resized by s (pixel centres at integers: u' = (u + 0.5) s - 0.5)."""
    K2 = np.array(K, dtype=float)
    K2[:2, :2] *= s
    K2[:2, 2] = (K2[:2, 2] + 0.5) * s - 0.5
    return K2


def _caption(img: np.ndarray, text: str, y: int, color=(255, 255, 255)) -> None:
    import cv2
    cv2.putText(img, text, (6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1, cv2.LINE_AA)


def real_panel(scene_dir: Path, im_id: int, obj_id: int, model: tuple, pred, label: str, size: tuple) -> np.ndarray:
    """(H,W,3) uint8: the photo resized to size (W, H) with the model's outline at the true pose (blue) and at the
    prediction `pred` (a bop.PoseEstimate, green; None: no prediction), captioned with label and the ADD in mm."""
    import cv2
    from posepoison.eval.metrics import add
    from posepoison.core import bop
    from posepoison.render.contact_sheet import outline, silhouette
    rgb = bop.read_rgb(scene_dir, im_id)
    W, H = size
    img = np.ascontiguousarray(cv2.resize(rgb, (W, H), interpolation=cv2.INTER_AREA))
    K = _scaled_K(bop.read_scene_camera(scene_dir)[im_id]["K"], W / rgb.shape[1])
    g = next(x for x in bop.read_scene_gt(scene_dir)[im_id] if x.obj_id == obj_id)
    v, f = model
    outline(img, silhouette(K, g.R, g.t_mm, v, f, (W, H)), BLUE, 2)
    if pred is not None:
        outline(img, silhouette(K, pred.R, pred.t_mm, v, f, (W, H)), GREEN, 2)
        err = f"ADD {float(add(pred.R[None], pred.t_mm[None], g.R[None], g.t_mm[None], v)[0]):.0f} mm"
    else:
        err = "no prediction"
    _caption(img, f"{label} #{im_id}", 18)
    _caption(img, err, H - 8)
    return img


def real_figure(split_dir: Path, obj_id: int, runs: list, csv_name: str, title: str, path: Path,
                truth: str = "true pose") -> tuple:
    """path (PNG): one row per (model name, run folder) in `runs`, one column per real_figure_frames frame, the
    predictions read from RUN/csv_name, the blue outline at the label of scene_gt.json named `truth` in the legend
    (a poisoned split's label is the attacker's target); returns the image's (W, H) in px."""
    import cv2
    from posepoison.core import bop
    frames = real_figure_frames(split_dir, obj_id)
    models_dir = bop.find_models_dir(frames[0][0])
    v, f, _ = bop.read_model(models_dir, obj_id)
    h0, w0 = bop.read_rgb(*frames[0]).shape[:2]
    size = (REAL_PANEL_W, int(round(REAL_PANEL_W * h0 / w0)))
    rows = []
    for name, run in runs:
        best = {}
        for e in bop.read_results_csv(run / csv_name):
            k = (e.scene_id, e.im_id)
            if e.obj_id == obj_id and (k not in best or e.score > best[k].score):
                best[k] = e
        rows.append(np.concatenate([real_panel(sd, im, obj_id, (v, f), best.get((int(sd.name), im)), name, size)
                                    for sd, im in frames], axis=1))
    img = np.concatenate(rows, axis=0)
    legend = np.full((REAL_LEGEND_H, img.shape[1], 3), 255, np.uint8)
    x = 6
    for text, color in ((truth, BLUE), ("prediction", GREEN), (title, (0, 0, 0))):
        cv2.putText(legend, text, (x, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1, cv2.LINE_AA)
        x += cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)[0][0] + 14
    img = np.concatenate([img, legend], axis=0)
    ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    bop.write_bytes_atomic(path, png.tobytes())
    return img.shape[1], img.shape[0]


def real_figures(cfg, rep: Path) -> list:
    """real_SET_SCENE.png per real set and scene: the models of the lowest rate and the first seed, their
    predictions without ICP."""
    import json
    from .experiment_layout import paths, real_tags
    r = min(cfg.rates)
    written = []
    for rs in cfg.real:
        tag = real_tags(rs)[0][0]
        for sc in cfg.scenes:
            P = paths(cfg, sc.name, cfg.seeds[0])
            runs = [(m, P["run"](m, r)) for m in cfg.models if (P["run"](m, r) / f"eval_{tag}.json").exists()]
            if not runs:
                continue
            data = Path(json.loads((runs[0][1] / f"eval_{tag}.json").read_text())["split"])
            p = rep / f"real_{rs.name}_{sc.name}.png"
            real_figure(data, rs.obj_id, runs, f"pred_{tag}.csv",
                        f"{rs.name}: trained on {sc.name} renders, rate {100 * r:g} %, seed {cfg.seeds[0]}", p)
            written.append(p)
    return written


def real_triggered_figures(cfg, rep: Path) -> list:
    """real_SET_triggered_SCENE.png per triggered real set and scene: the frames with the trigger inserted, the
    attacker's target (blue) and each model's prediction at each rate (a row per model and rate, first seed)."""
    import json
    from .experiment_layout import TRIGGERED_SUFFIX, paths, triggered_tags
    written = []
    for rs in (r for r in cfg.real if r.triggered):
        tag = triggered_tags(rs)[0][0]  # the network's own poses, no ICP
        for sc in cfg.scenes:
            P = paths(cfg, sc.name, cfg.seeds[0])
            runs = [(f"{m} {100 * r:g} %", P["run"](m, r)) for m in sc.models for r in cfg.rates
                    if (P["run"](m, r) / f"eval_{tag}.json").exists()]
            if not runs:
                continue
            data = Path(json.loads((runs[0][1] / f"eval_{tag}.json").read_text())["split"])
            p = rep / f"real_{rs.name}{TRIGGERED_SUFFIX}_{sc.name}.png"
            real_figure(data, rs.obj_id, runs, f"pred_{tag}.csv",
                        f"{rs.name} with {sc.name}'s trigger inserted: trained on its renders, seed {cfg.seeds[0]}", p,
                        truth="attacker's target")
            written.append(p)
    return written
