# SPDX-License-Identifier: Apache-2.0
"""python -m dpmt: the command-line tool's three commands through the Python package.

    python -m dpmt info MODEL
    python -m dpmt verify MODEL [--precision fp32|bf16w|int8w|bf16]
    python -m dpmt track --model M --input STACK.nii.gz [--mask MASK.nii.gz] --output POSES.csv
                         [--order stored|interleaved] [--horizon N] [--gate DEG] [--persistence N]
                         [--ramp DEG] [--anchors N]

`track` runs dpmt.track_stack and writes one row per acquisition: the estimate (t, slice, lost,
rx, ry, rz, z), the world rotation (wrx, wry, wrz), the tracker's brain centre (cx, cy, cz) and
the plane it would excite next (px, py, pz, nx, ny, nz, steered; empty after the last). The
built `dpmt track` writes the long format with every prediction (cli/README.md). Exit status:
0 on success, 2 for a usage error, 1 for any other error (one line on stderr).
"""
from __future__ import annotations

import argparse
import csv
import sys

import numpy as np

from . import PRECISIONS

PROG = "python -m dpmt"


def _info(args) -> int:
    import dpmt
    m = dpmt.Model(args.model)
    for k, v in m.info.items():
        print(f"{k:28s} {v}")
    return 0


def _verify(args) -> int:
    import dpmt
    m = dpmt.Model(args.model)
    n = int(m.info["num_self_tests"])
    if n == 0:
        raise ValueError(f"{args.model} has no self-test vectors")
    failed = 0
    for i in range(n):
        r = m.self_test(i, args.precision)
        print(f"self-test {i}: window {r['window']} horizon {r['horizon']}  max|err| estimates "
              f"{r['max_abs_error_estimates']:.3g}  predictions {r['max_abs_error_predictions']:.3g}  tolerance "
              f"{r['tolerance']:.3g}  {'PASS' if r['passed'] else 'FAIL'}")
        failed += not r["passed"]
    print(f"{'FAILED' if failed else 'all self-tests passed'} ({m.info['kernels']} kernels, {args.precision})")
    return 1 if failed else 0


def _track(args) -> int:
    import dpmt
    import nibabel as nib
    m = dpmt.Model(args.model)
    n = nib.load(args.input).shape[2]
    order = list(range(n)) if args.order == "stored" else list(range(0, n, 2)) + list(range(1, n, 2))
    t = dpmt.track_stack(m, args.input, args.mask, order=order, horizon=args.horizon, gate_deg=args.gate,
                         persistence=args.persistence, ramp_deg=args.ramp, gate_anchors=args.anchors)
    with open(args.output, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t", "slice", "lost", "rx", "ry", "rz", "z", "wrx", "wry", "wrz", "cx", "cy", "cz",
                    "px", "py", "pz", "nx", "ny", "nz", "steered"])
        for i, k in enumerate(t.order):
            plane = ([*t.next_planes[i].centre_mm, *t.next_planes[i].e_n, int(t.steered[i])]
                     if i < len(t.next_planes) and t.reference >= 0 else [""] * 7)
            w.writerow([i, int(k), int(t.lost[i]), *(f"{v:.9g}" for v in t.estimates[i]),
                        *(f"{v:.9g}" for v in t.rotation_world[i]), *(f"{v:.9g}" for v in t.brain_centre_mm[i]),
                        *(f"{v:.9g}" if not isinstance(v, str) else v for v in plane)])
    print(f"{PROG} track: {len(t.order)} slices, {int(t.lost.sum())} lost, {int(np.sum(t.steered))} steered; "
          f"wrote {args.output}", file=sys.stderr)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("info", help="what a model file holds")
    p.add_argument("model")
    p = sub.add_parser("verify", help="run a model's embedded self-tests through the engine")
    p.add_argument("model")
    p.add_argument("--precision", choices=list(PRECISIONS), default="fp32")
    p = sub.add_parser("track", help="track a NIfTI stack through the tracker")
    p.add_argument("--model", required=True)
    p.add_argument("--input", required=True, help="NIfTI stack, slices on the third axis")
    p.add_argument("--mask", default=None, help="its brain mask (needed by mask-centred models)")
    p.add_argument("--output", required=True, help="CSV, one row per acquisition")
    p.add_argument("--order", choices=["stored", "interleaved"], default="stored")
    p.add_argument("--horizon", type=int, default=10)
    import dpmt
    p.add_argument("--gate", type=float, default=dpmt.DEFAULT_GATE_DEG, help="the tracker's gate (degrees)")
    p.add_argument("--persistence", type=int, default=dpmt.DEFAULT_PERSISTENCE)
    p.add_argument("--ramp", type=float, default=dpmt.DEFAULT_RAMP_DEG, help="the soft gate's ramp (degrees)")
    p.add_argument("--anchors", type=int, default=dpmt.DEFAULT_GATE_ANCHORS, help="the gate's anchors")
    args = ap.parse_args(argv)
    try:
        return {"info": _info, "verify": _verify, "track": _track}[args.command](args)
    except Exception as e:  # noqa: BLE001 - one line for any failure, as the built tool
        print(f"{PROG} {args.command}: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
