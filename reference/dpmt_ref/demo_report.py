# SPDX-License-Identifier: Apache-2.0
"""Compares `dpmt track` output with the simulator's truth and prints the demo report.

    /usr/bin/python3 -m dpmt_ref.demo_report --poses poses.csv --truth truth.csv --plot demo.png \
        [--anatomy "Colin27 adult template (not seen in training)"]
"""
from __future__ import annotations

import argparse
import os
import csv
import sys

import numpy as np

from .geometry import rotvec_geodesic_deg


def read_csv(path, cols):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows or any(c not in rows[0] for c in cols):
        raise ValueError(f"{path}: expected columns {cols}")
    return rows


def _parser():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--poses", required=True)
    ap.add_argument("--truth", required=True)
    ap.add_argument("--plot", required=True)
    ap.add_argument("--anatomy", default="")
    ap.add_argument("--title", default="", help="plot title (anatomy, seed)")
    ap.add_argument("--summary", default=None, help="dpmt track's JSON summary (marks lost slices)")
    ap.add_argument("--show-relative-to", default=None, metavar="DIR",
                    help="print the plot's path relative to DIR (where the user started the demo)")
    ap.add_argument("--held-out", default=None, metavar="METRICS.json",
                    help="the model's held-out evaluation metrics, printed beside this run's errors")
    return ap


def _print_errors(est, pred, truth, anatomy):
    """The per-slice table and the summary lines; returns the last estimated acquisition."""
    T, n = len(truth), len(est)
    print(f"\nanatomy: {anatomy}" if anatomy else "")
    print(f"{'t':>3} {'est err deg':>11} {'z err mm':>9} {'1-step pred err deg':>20}")
    est_err, osp_err = [], []
    for t in range(n):
        e = float(rotvec_geodesic_deg(est[t][:3], truth[t, :3]))
        ze = abs(est[t][3] - truth[t, 3])
        est_err.append(e)
        line = f"{t:>3} {e:>11.2f} {ze:>9.2f}"
        if (t, 1) in pred and t + 1 < T:
            o = float(rotvec_geodesic_deg(pred[(t, 1)][:3], truth[t + 1, :3]))
            osp_err.append(o)
            line += f" {o:>20.2f}"
        print(line)
    last = n - 1
    msp = [float(rotvec_geodesic_deg(pred[(last, h)][:3], truth[last + h, :3]))
           for h in range(1, T - last) if (last, h) in pred]
    # zero velocity: hold the last estimate
    zv = [float(rotvec_geodesic_deg(est[last][:3], truth[last + h, :3])) for h in range(1, len(msp) + 1)]
    print(f"\nsummary over {n} slices: estimation {np.mean(est_err):.2f} deg (mean geodesic; each slice as "
          f"estimated at its own push), "
          f"one-step prediction {np.mean(osp_err) if osp_err else float('nan'):.2f} deg")
    if msp:
        print(f"predictions after the last slice ({len(msp)} steps): mean {np.mean(msp):.2f} deg; "
              f"holding the last estimate (zero velocity) would give {np.mean(zv):.2f} deg")
    return last


def _lost_acquisitions(summary_path):
    import json
    try:
        with open(summary_path) as f:
            s = json.load(f)
        order = s.get("acquisition_order", [])
        return [order.index(k) for k in s.get("lost_slice_indices", []) if k in order]
    except (OSError, ValueError) as e:
        print(f"demo: warning: cannot read {summary_path}: {e}", file=sys.stderr)
        return []


def _print_held_out(path):
    import json
    try:
        with open(path) as f:
            h = json.load(f)
        newest = h.get("est_newest_deg")
        own = (f"estimation {h['est_deg']:.2f} deg (the window's estimates as its last push reports them; "
               f"the newest slice alone {newest:.2f})" if newest is not None else f"estimation {h['est_deg']:.2f} deg")
        print(f"the same model on held-out fetal atlas weeks ({h.get('n_sequences')} sequences, "
              f"{path}): {own}, one-step {h['osp_deg']:.2f}, "
              f"multi-step {h['msp_deg']:.2f} (zero velocity {h['zero_velocity_msp_deg']:.2f})")
    except (OSError, ValueError, KeyError) as e:
        print(f"demo: warning: cannot read {path}: {e}", file=sys.stderr)


def _plot(est, pred, truth, last, lost, title, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    T, n = len(truth), len(est)
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.8))
    names = ["rotation vector x (deg)", "rotation vector y (deg)", "rotation vector z (deg)",
             "slice position z (mm)"]
    for i, ax in enumerate(axes):
        sc = 1.0 if i == 3 else 180 / np.pi
        ax.plot(range(T), truth[:, i] * sc, "k-", label="truth")
        ax.plot(range(n), [est[t][i] * sc for t in range(n)], "o-", color="tab:blue", label="estimate")
        ph = [h for h in range(1, T - last) if (last, h) in pred]
        ax.plot([last + h for h in ph], [pred[(last, h)][i] * sc for h in ph], "s--", color="tab:orange",
                label="prediction")
        for j, t in enumerate(lost):
            ax.axvline(t, color="tab:red", alpha=0.4, lw=4, label="lost slice" if j == 0 else None)
        ax.set_title(names[i], fontsize=10)
        ax.set_xlabel("acquisition (from 0)")
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        poses = read_csv(args.poses, ["t", "slice", "horizon", "rx", "ry", "rz", "z"])
        truth_rows = read_csv(args.truth, ["t", "rx", "ry", "rz", "z"])
    except (OSError, ValueError) as e:
        print(f"demo: error: {e}", file=sys.stderr)
        return 1
    truth = np.array([[float(r[k]) for k in ("rx", "ry", "rz", "z")] for r in truth_rows])
    est, pred = {}, {}
    for r in poses:
        t, h = int(r["t"]), int(r["horizon"])
        v = np.array([float(r[k]) for k in ("rx", "ry", "rz", "z")])
        (est if h == 0 else pred)[(t, h) if h else t] = v
    last = _print_errors(est, pred, truth, args.anatomy)
    lost = _lost_acquisitions(args.summary) if args.summary else []
    if args.held_out:
        _print_held_out(args.held_out)
    _plot(est, pred, truth, last, lost, args.title, args.plot)
    shown = os.path.relpath(os.path.abspath(args.plot), args.show_relative_to) if args.show_relative_to else args.plot
    print(f"plot: {shown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
