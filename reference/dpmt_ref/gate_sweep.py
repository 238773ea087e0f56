# SPDX-License-Identifier: Apache-2.0
"""Chooses the tracker's gate on the validation weeks: runs the closed loop
(dpmt_ref.closed_loop) for a grid of gate policies on synthetic and on recorded head motion, and
picks the one with the lowest synthetic error among those that keep recorded motion within a
margin of the fixed plan (steering must not hurt slow motion) and the position within 0.5 mm.

    cd reference && /usr/bin/python3 -m dpmt_ref.gate_sweep --model ../models/M/M.dpmt \
        --trajectory ../out/trajectories/mcflirt_peak30.csv --out ../models/M/closed_loop/gate-sweep

The grid: every (gate_anchors, ramp_deg) pair with its gates, persistence 1 (the tracker's
parameters; include/dpmt/dpmt.h, dpmt_tracker_config). Never run it on the held-out weeks: the
choice would then flatter the held-out figures. Writes gate_sweep.json and gate_sweep.md in
--out (one row per policy, the chosen one in bold).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from . import closed_loop

PROG = "dpmt-gate-sweep"
VALIDATION = (24, 25)
#: (gate_anchors, gates) of the default grid; each with every ramp of RAMPS
GRID = ((1, (28, 32, 36, 40)), (2, (16, 20, 24, 28)), (3, (16, 20, 24, 28)), (4, (16, 20, 24, 28)))
RAMPS = (0.0, 10.0)


def sweep(model, trajectory, weeks=VALIDATION, per_week=40, seed=1, grid=GRID, ramps=RAMPS, progress=True):
    """Rows {anchors, ramp, gate, synthetic, recorded, ...} of every policy of the grid."""
    rows = []
    for anchors, gates in grid:
        for ramp in ramps:
            res = {}
            for motion, traj in (("synthetic", None), ("recorded", trajectory)):
                res[motion] = closed_loop.evaluate(model, weeks, per_week, seed, trajectory=traj, gates=tuple(gates),
                                                   policy={"persistence": 1, "ramp_deg": ramp, "gate_anchors": anchors})
            for g in gates:
                k = closed_loop.steered_key(g)
                s, r = res["synthetic"], res["recorded"]
                rows.append({"anchors": anchors, "ramp_deg": ramp, "gate_deg": float(g),
                             "synthetic_deg": s[k]["orientation_deg"]["mean"], "synthetic_x_fixed": s[k]["orientation_vs_fixed"],
                             "recorded_deg": r[k]["orientation_deg"]["mean"],
                             "recorded_minus_fixed_deg": r[k]["orientation_deg"]["mean"] - r["fixed"]["orientation_deg"]["mean"],
                             "position_minus_fixed_mm": max(s[k]["position_minus_fixed_mm"], r[k]["position_minus_fixed_mm"]),
                             "fixed_synthetic_deg": s["fixed"]["orientation_deg"]["mean"],
                             "fixed_recorded_deg": r["fixed"]["orientation_deg"]["mean"]})
            if progress:
                print(f"[{PROG}] anchors {anchors}, ramp {ramp:g}: gates {list(gates)} done", file=sys.stderr, flush=True)
    return rows


def choose(rows, margin_deg=0.4, position_mm=0.5):
    """The row with the lowest synthetic error whose recorded cost is at most margin_deg and whose
    position cost is at most position_mm; None when no row qualifies."""
    ok = [r for r in rows if r["recorded_minus_fixed_deg"] <= margin_deg and r["position_minus_fixed_mm"] <= position_mm]
    return min(ok, key=lambda r: r["synthetic_x_fixed"]) if ok else None


def report(rows, chosen, args) -> str:
    lines = [f"# Gate sweep ({args['model']}, weeks {args['weeks']}, {args['per_week']} acquisitions per week, "
             f"seed {args['seed']})", "",
             f"Closed loop through dpmt.Tracker, persistence 1; mean orientation error of slices 1..9 (deg). "
             f"The choice: the lowest synthetic error with recorded motion at most {args['margin_deg']:g} deg above "
             f"the fixed plan and position at most 0.5 mm above it. Fixed plan: synthetic "
             f"{rows[0]['fixed_synthetic_deg']:.2f}, recorded {rows[0]['fixed_recorded_deg']:.2f}.", "",
             "| anchors | ramp (deg) | gate (deg) | synthetic | x fixed | recorded | - fixed | position - fixed (mm) |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        b = "**" if r is chosen else ""
        lines.append(f"| {b}{r['anchors']}{b} | {b}{r['ramp_deg']:g}{b} | {b}{r['gate_deg']:g}{b} | "
                     f"{r['synthetic_deg']:.2f} | {b}{r['synthetic_x_fixed']:.3f}{b} | {r['recorded_deg']:.2f} | "
                     f"{b}{r['recorded_minus_fixed_deg']:+.2f}{b} | {r['position_minus_fixed_mm']:+.2f} |")
    lines += ["", "Chosen: " + (f"gate {chosen['gate_deg']:g} deg, anchors {chosen['anchors']}, ramp {chosen['ramp_deg']:g} deg"
                                if chosen else "none qualifies")]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--model", required=True, help=".dpmt model (slice_mask centring)")
    ap.add_argument("--trajectory", required=True, metavar="CSV",
                    help="recorded head motion (dpmt_ref.recorded_motion writes one)")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--weeks", type=int, nargs="+", default=list(VALIDATION), help="validation atlas weeks")
    ap.add_argument("--per-week", type=int, default=40)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--margin", type=float, default=0.4, metavar="DEG",
                    help="the most recorded motion may cost against the fixed plan")
    args = ap.parse_args(argv)
    try:
        if set(args.weeks) & {26, 27, 28, 36, 37}:
            raise ValueError("the gate is chosen on validation weeks, not the held-out 26-28 and 36-37")
        t0 = time.time()
        rows = sweep(args.model, args.trajectory, args.weeks, args.per_week, args.seed)
    except Exception as e:  # noqa: BLE001 - one line for any failure
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 1
    chosen = choose(rows, args.margin)
    meta = {"model": args.model, "weeks": args.weeks, "per_week": args.per_week, "seed": args.seed,
            "margin_deg": args.margin, "trajectory": args.trajectory, "seconds": round(time.time() - t0, 1)}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "gate_sweep.json").write_text(json.dumps({**meta, "rows": rows, "chosen": chosen}, indent=2) + "\n")
    md = report(rows, chosen, meta)
    (out / "gate_sweep.md").write_text(md)
    print(md, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
