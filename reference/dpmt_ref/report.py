# SPDX-License-Identifier: Apache-2.0
"""The evaluation's outputs (reference/EVALUATION.md, "Outputs"): metrics.json, report.md,
error_per_timestep.png, trajectory.png and sequences.csv, from an :class:`protocol.Evaluation`.
"""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

# the report rows of the predictors, in order (label from metrics["predictors"] when present)
_BASELINE_ORDER = ("zero_velocity", "ar", "lin", "ridge")
_PLOT_STYLE = {"zero_velocity": ("s--", "C3", "zero velocity"), "ar": ("^--", "C2", "AR"),
               "lin": ("v--", "C4", "linear extrapolator"), "ridge": ("d--", "C5", "ridge on estimates")}


def _f(x, nd=2) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


def _predictor_keys(m: dict):
    return [k for k in _BASELINE_ORDER if f"{k}_msp_deg" in m]


def _header(m: dict) -> list:
    cfg, mi = m["config"], m["model"]
    recorded = cfg["mode"] == "recorded"
    L = ["# dpmt evaluation report", ""]
    L.append(f"- model: `{mi['path']}` (sha256 `{mi['sha256'][:16]}...`, {mi['parameters']:,} parameters, "
             f"input {mi['input_size']} px, kernels {mi['kernels']})")
    L.append(f"- motion: {cfg['mode']}" + (f" from {', '.join(cfg['trajectory_files'])} "
                                            f"(amplitude {cfg['amplitude']})" if recorded else
                                            f" (cubic splines, speed K = 4..8, control values "
                                            f"+-{cfg['motion_range_deg']:g} deg)")
             + f"; initial rotation Euler angles +-{cfg['init_range_deg']:g} deg")
    if m.get("own_volumes"):
        L.append("- volumes of your own (numbered where a week would be): "
                 + ", ".join(f"{k} = {v}" for k, v in m["own_volumes"].items()))
    L.append(f"- held-out weeks {cfg['weeks']}, {cfg['per_speed']} sequences per "
             f"{'file' if recorded else 'speed'} per week, {m['n_sequences']} sequences; "
             f"seed {m['seed']}; {cfg['n_est']} estimation + {cfg['n_pred']} prediction steps; "
             f"no lost slice in the main set")
    L.append(f"- every network input ran through the C engine ({m['n_engine_windows']} windows); "
             f"wall time {m['wall_time_s']:.1f} s")
    L.append("- rotation error: geodesic angle of R_est R_true^T (deg, primary) and the paper's "
             "angle-axis component MSE (deg^2); see reference/EVALUATION.md")
    return L


def _targets_and_overall(m: dict) -> list:
    L = ["", "## Targets", "", "| target | value | status |", "|---|---|---|"]
    vals = {"estimation": f"{_f(m['est_deg'])} deg", "osp": f"{_f(m['osp_deg'])} deg",
            "msp": f"{_f(m['msp_deg'])} deg",
            "msp_vs_zero_velocity": f"MSP / zero velocity = {_f(m['msp_zero_velocity_fraction'])}",
            "msp_vs_linear": f"MSP {_f(m['msp_deg'])} vs linear {_f(m.get('lin_msp_deg'))} deg",
            "vs_ridge": f"OSP {_f(m['osp_deg'])} vs {_f(m.get('ridge_osp_deg'))}, MSP {_f(m['msp_deg'])} vs "
                        f"{_f(m.get('ridge_msp_deg'))} deg"}
    for k, t in m["targets"].items():
        L.append(f"| {t['description']} | {vals.get(k, '')} | {'met' if t['met'] else 'not met'} |")
    L += ["", "## Overall", "",
          "| metric | estimation | OSP | MSP |", "|---|---|---|---|",
          f"| geodesic (deg) | {_f(m['est_deg'])} | {_f(m['osp_deg'])} | {_f(m['msp_deg'])} |",
          f"| component MSE (deg^2) | {_f(m['est_mse_deg2'], 1)} | {_f(m['osp_mse_deg2'], 1)} | "
          f"{_f(m['msp_mse_deg2'], 1)} |",
          f"| z MAE (mm) | {_f(m['z_mae_mm'])} | | {_f(m['z_pred_mae_mm'])} (predictions) |",
          "", f"Estimation is the mean over the window's {m['config']['n_est']} estimates as the last push reports "
              f"them (each from the whole window when the model carries an output correction); the newest "
              f"slice's own estimate, what steering uses, is {_f(m.get('est_newest_deg'))} deg.",
          "", "Per-sequence spread (geodesic deg): " + "; ".join(
              f"{k.replace('_deg', '')} median {_f(v.get('median'))}, p90 {_f(v.get('p90'))}, "
              f"max {_f(v.get('max'))}" for k, v in m["distribution"].items()), ""]
    return L


def _baselines(m: dict) -> list:
    labels = {k: v.get("label", k) for k, v in m.get("predictors", {}).items()}
    L = ["## Baselines (from the same engine estimates; the linear extrapolator is fitted on true poses, so fed "
         "estimates it is a strawman: the ridge predictor is the fair one)", "",
         "| predictor | OSP (deg) | MSP (deg) | OSP MSE (deg^2) | MSP MSE (deg^2) |", "|---|---|---|---|---|",
         f"| model | {_f(m['osp_deg'])} | {_f(m['msp_deg'])} | {_f(m['osp_mse_deg2'], 1)} | {_f(m['msp_mse_deg2'], 1)} |"]
    for k in _predictor_keys(m):
        L.append(f"| {labels.get(k, k)} | {_f(m[f'{k}_osp_deg'])} | {_f(m[f'{k}_msp_deg'])} | "
                 f"{_f(m.get(f'{k}_osp_mse_deg2'), 1)} | {_f(m.get(f'{k}_msp_mse_deg2'), 1)} |")
    t = m["baselines_on_truth"]
    short = {"zero_velocity": "zero velocity", "ar": "AR", "lin": "linear extrapolator", "ridge": "ridge"}
    on_truth = ", ".join(f"{short[k]} OSP {_f(t[f'{k}_osp_deg'])} / MSP {_f(t[f'{k}_msp_deg'])} deg"
                         for k in _BASELINE_ORDER if f"{k}_osp_deg" in t)
    L += ["", "For reference, the baselines fed the *true* poses of the estimation timesteps "
          f"(motion predictability, no model): {on_truth} (`lin_truth_msp_deg` "
          f"{_f(m.get('lin_truth_msp_deg'))} deg: the predictability floor of this set). The ridge predictor "
          "is fitted on estimates, so it is not run on true poses.", ""]
    return L


def _group_table(m: dict, title: str, key: str, label: str) -> list:
    rows = ["## " + title, "",
            f"| {label} | n | est (deg) | OSP (deg) | MSP (deg) | est MSE | OSP MSE | MSP MSE | "
            "z MAE (mm) | zero-vel. MSP | AR MSP |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for g, v in m[key].items():
        rows.append(f"| {g} | {v['n_sequences']} | {_f(v['est_deg'])} | {_f(v['osp_deg'])} | "
                    f"{_f(v['msp_deg'])} | {_f(v['est_mse_deg2'], 1)} | {_f(v['osp_mse_deg2'], 1)} | "
                    f"{_f(v['msp_mse_deg2'], 1)} | {_f(v['z_mae_mm'])} | "
                    f"{_f(v['zero_velocity_msp_deg'])} | {_f(v['ar_msp_deg'])} |")
    return rows + [""]


def _probe_table(m: dict) -> list:
    pr, cfg = m["lost_slice_probe"], m["config"]
    if not pr:
        return []
    L = ["## Lost-slice probe (paper Table 2)", "",
         f"{pr['none']['n_sequences']} sequences (the first {cfg['probe_per_speed']} of each week and "
         f"{'file' if cfg['mode'] == 'recorded' else 'speed'} of the main set), an all-zero slice at one position.",
         "", "| lost slice | est (deg) | OSP (deg) | MSP (deg) | est MSE | OSP MSE | MSP MSE | "
         "error at lost timestep (deg) |", "|---|---|---|---|---|---|---|---|"]
    for k, v in pr.items():
        L.append(f"| {k} | {_f(v['est_deg'])} | {_f(v['osp_deg'])} | {_f(v['msp_deg'])} | "
                 f"{_f(v['est_mse_deg2'], 1)} | {_f(v['osp_mse_deg2'], 1)} | "
                 f"{_f(v['msp_mse_deg2'], 1)} | {_f(v.get('lost_timestep_est_deg'))} |")
    return L + [""]


def _timestep_table(m: dict) -> list:
    pt = m["per_timestep"]
    keys = [k for k in _BASELINE_ORDER if f"{k}_deg" in pt]
    names = {"zero_velocity": "zero velocity", "ar": "AR", "lin": "linear", "ridge": "ridge"}
    L = ["## Per timestep (geodesic deg)", "",
         "| t | phase | model | model MSE (deg^2) | " + " | ".join(names[k] for k in keys) + " | z MAE (mm) |",
         "|---|---|---|---|" + "---|" * len(keys) + "---|"]
    for i, t in enumerate(pt["t"]):
        L.append(f"| {t} | {pt['phase'][i]} | {_f(pt['model_deg'][i])} | {_f(pt['model_mse_deg2'][i], 1)} | "
                 + " | ".join(_f(pt[f"{k}_deg"][i]) for k in keys) + f" | {_f(pt['model_z_mae_mm'][i])} |")
    return L + ["", "Plots: `error_per_timestep.png`, `trajectory.png`.", ""]


def report_markdown(m: dict) -> str:
    recorded = m["config"]["mode"] == "recorded"
    L = _header(m) + _targets_and_overall(m) + _baselines(m)
    L += _group_table(m, "Per trajectory file" if recorded else "Per speed (K control points)", "per_speed",
                      "file" if recorded else "K")
    L += _group_table(m, "Per week", "per_week", "week")
    L += _probe_table(m) + _timestep_table(m)
    return "\n".join(L)


def _plot_errors(plt, m: dict, out: Path):
    pt, n_est = m["per_timestep"], m["config"]["n_est"]
    # Acquisitions counted from 0, as dpmt track and the demo count them (metrics.json keeps its 1-based "t").
    t = np.asarray(pt["t"]) - 1
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    ax = axes[0]
    ax.plot(t, pt["model_deg"], "o-", label="dpmt (engine)", color="C0")
    tp = t[n_est - 1:]
    for k in _BASELINE_ORDER:
        if f"{k}_deg" in pt:
            style, color, label = _PLOT_STYLE[k]
            label = f"AR({m['config']['ar_order']})" if k == "ar" else label
            ax.plot(tp, pt[f"{k}_deg"][n_est - 1:], style, label=label, color=color)
    ax.axvline(n_est - 0.5, color="grey", lw=0.8, ls=":")
    ax.set_xlabel(f"acquisition (from 0; 0-{n_est - 1} estimation, {n_est}-{len(t) - 1} prediction)")
    ax.set_ylabel("mean geodesic error (deg)")
    ax.set_xticks(t)
    ax.legend()
    ax.set_title(f"rotation error, {m['n_sequences']} sequences")
    ax = axes[1]
    ax.plot(t, pt["model_z_mae_mm"], "o-", color="C0")
    ax.axvline(n_est - 0.5, color="grey", lw=0.8, ls=":")
    ax.set_xlabel("acquisition (from 0)")
    ax.set_ylabel("mean |z error| (mm)")
    ax.set_xticks(t)
    ax.set_title("slice position z")
    fig.tight_layout()
    fig.savefig(out / "error_per_timestep.png", dpi=110)
    plt.close(fig)


def _plot_example(plt, m: dict, out: Path):
    n_est, ex = m["config"]["n_est"], m["example_sequence"]
    truth, est, pred = (np.asarray(ex[k]) for k in ("truth", "est", "pred"))
    zv, ar = np.asarray(ex["zero_velocity"]), np.asarray(ex["ar"])
    t = np.arange(truth.shape[0])  # acquisitions from 0, as in the demo
    te, tpred = t[:n_est], t[n_est:]
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    names = ["rotation vector x (deg)", "rotation vector y (deg)", "rotation vector z (deg)", "slice position z (mm)"]
    for c, ax in enumerate(axes.ravel()):
        sc = (lambda v: np.degrees(v)) if c < 3 else (lambda v: v)
        ax.plot(t, sc(truth[:, c]), "k-", lw=1.5, label="truth")
        ax.plot(te, sc(est[:, c]), "o", color="C0", label="estimate")
        ax.plot(tpred, sc(pred[:, c]), "x-", color="C1", label="prediction")
        if c < 3:
            ax.plot(tpred, sc(zv[:, c]), ":", color="C3", label="zero velocity")
            ax.plot(tpred, sc(ar[:, c]), "--", color="C2", lw=0.9, label="AR")
        ax.axvline(n_est - 0.5, color="grey", lw=0.8, ls=":")
        ax.set_ylabel(names[c])
        if c >= 2:
            ax.set_xlabel("acquisition (from 0)")
    axes[0, 0].legend(fontsize=8)
    grp = "K" if m["config"]["mode"] == "synthetic" else "file"
    fig.suptitle(f"week {ex['week']}, {grp} {ex['group']}, sequence {ex['index']}: "
                 f"est {ex['est_deg']:.2f} deg, MSP {ex['msp_deg']:.2f} deg (median-MSP sequence)")
    fig.tight_layout()
    fig.savefig(out / "trajectory.png", dpi=110)
    plt.close(fig)


def plots(m: dict, out: Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    _plot_errors(plt, m, out)
    _plot_example(plt, m, out)


def json_safe(o):
    if isinstance(o, dict):
        return {str(k): json_safe(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [json_safe(v) for v in o]
    if isinstance(o, (np.floating, float)):
        v = float(o)
        return v if math.isfinite(v) else None
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.bool_):
        return bool(o)
    return o


def write_outputs(ev, out_dir) -> Path:
    """metrics.json, report.md, error_per_timestep.png, trajectory.png and sequences.csv."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    m = ev.metrics
    with open(out / "metrics.json", "w") as f:
        json.dump(json_safe(m), f, indent=1)
        f.write("\n")
    (out / "report.md").write_text(report_markdown(m))
    plots(m, out)
    n_est = m["config"]["n_est"]
    extra = [k for k in ("lin", "ridge") if k in ev.predictor_geo]
    with open(out / "sequences.csv", "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["week", "group", "index", "est_deg", "osp_deg", "msp_deg", "z_mae_mm",
                     "zero_velocity_msp_deg", "ar_msp_deg"] + [f"{k}_msp_deg" for k in extra])
        for i, s in enumerate(ev.specs):
            wr.writerow([s.week, s.group, s.index, f"{ev.geo[i, :n_est].mean():.4f}",
                         f"{ev.geo[i, n_est]:.4f}", f"{ev.geo[i, n_est:].mean():.4f}",
                         f"{ev.zerr[i, :n_est].mean():.4f}", f"{ev.zv_geo[i].mean():.4f}",
                         f"{ev.ar_geo[i].mean():.4f}"] + [f"{ev.predictor_geo[k][i].mean():.4f}" for k in extra])
    return out
