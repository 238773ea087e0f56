# SPDX-License-Identifier: Apache-2.0
"""Evaluate a .dpmt model through the C engine on held-out simulated acquisitions.

    cd reference && /usr/bin/python3 -m dpmt_ref.evaluate --model M.dpmt --out DIR \
        [--weeks 26 27 28 36 37] [--per-speed 32] [--probe-per-speed 8] [--seed 7] \
        [--trajectories DIR] [--amplitude A] [--quick]

Every network input goes through the C engine (``engine.Model`` ->
``Session.run_window``), never through PyTorch.  See reference/EVALUATION.md for the
protocol, metric definitions and the baselines; in short:

* Main set: for every held-out atlas week and every speed K = 4..8, ``per_speed``
  synthetic sequences (10 estimation + 10 prediction timesteps, no lost slice), each
  drawn from its own generator ``default_rng([seed, 0, week, K, i])`` so any subset
  (``--quick``, the probe) is the same sequences as the full run.
* Trajectory mode (``--trajectories DIR``): recorded motion from every ``*.csv`` in DIR
  instead of splines; per week and file, ``per_speed`` random start rows and initial
  rotations from ``default_rng([seed, 1, week, crc32(file name), i])``; "per speed" then
  means per file.
* Metrics: rotation error as the geodesic angle (primary) and as the paper's angle-axis
  component MSE (deg^2); estimation = mean over the 10 estimation timesteps, OSP = first
  prediction, MSP = mean over the 10 predictions; z MAE (mm) on the estimates.
* Baselines from the same engine estimates (:mod:`baselines`, one protocol): zero velocity
  (hold the last estimate), AR(2) with intercept per component in the chart of the last
  estimate, the linear extrapolator fitted on simulated training motion, and the ridge map from
  the estimates fitted on the engine's estimates of validation windows (weeks 24 and 25,
  ``--ridge-weeks``).
* Lost-slice probe (the paper's Table 2): the first ``probe_per_speed`` sequences of
  each (week, speed) again, with an all-zero slice at position 1..10.

Outputs in ``--out``: metrics.json, report.md, error_per_timestep.png, trajectory.png,
sequences.csv (one row per main-set sequence).

The parts: :mod:`metrics` (errors and summaries), :mod:`baselines` (the predictors),
:mod:`protocol` (sequences, the engine runs, metrics.json's content), :mod:`report` (the
files); this module is the command line and keeps the names other code imports from here.
"""
from __future__ import annotations

import argparse
import os
import sys

from .baselines import (AR_ORDER, INIT_RANGE_DEG, LIN_FIT_SEED, LIN_FIT_TRAJECTORIES, MOTION_RANGE_DEG,  # noqa: F401
                        LinearPredictor, RidgePredictor, ar_forecast, fit_ar, zero_velocity_forecast)
from .metrics import component_mse_deg2, rotation_error_deg, sequence_errors, summarize  # noqa: F401
from .preprocess import whiten_stack  # noqa: F401  (streaming_eval imports it from here)
from .protocol import (DEFAULT_WEEKS, N_EST, N_PRED, NORMAL, PROG, RIDGE_FIT_PER_SPEED, RIDGE_FIT_WEEKS,  # noqa: F401
                       SPEEDS, TARGETS, Evaluation, EvaluationError, SequenceSpec, draw_batch, evaluate, progress_line)
from .report import write_outputs  # noqa: F401

__all__ = [
    "DEFAULT_WEEKS", "SPEEDS", "TARGETS", "rotation_error_deg", "component_mse_deg2",
    "sequence_errors", "zero_velocity_forecast", "ar_forecast", "fit_ar",
    "SequenceSpec", "draw_batch", "Evaluation", "evaluate", "summarize", "write_outputs",
    "main",
]


# --------------------------------------------------------------------------- CLI

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Evaluate a .dpmt model through the C engine on held-out simulated "
                    "acquisitions (estimation, one-step and multi-step prediction, baselines, "
                    "lost-slice probe). See reference/EVALUATION.md.",
        formatter_class=_HelpFormatter)
    p.add_argument("--model", required=True, metavar="M.dpmt", help="model file")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="output folder, created if needed (default: <repo>/out/eval/<model name>); a "
                        "folder under models/ that already holds a report is refused without --force")
    p.add_argument("--force", action="store_true",
                   help="allow replacing a shipped report (a folder under models/ with metrics.json)")
    p.add_argument("--weeks", type=int, nargs="+", default=list(DEFAULT_WEEKS), metavar="W",
                   help="held-out atlas weeks")
    p.add_argument("--per-speed", type=int, default=32, metavar="N",
                   help="sequences per speed K (or per trajectory file) per week")
    p.add_argument("--probe-per-speed", type=int, default=8, metavar="N",
                   help="sequences per speed per week in the lost-slice probe (0: no probe)")
    p.add_argument("--seed", type=int, default=7, help="base random seed")
    p.add_argument("--trajectories", metavar="DIR", default=None,
                   help="evaluate on recorded motion: every *.csv (t,rx,ry,rz radians) in DIR")
    p.add_argument("--amplitude", type=float, default=1.0, metavar="A",
                   help="scale of the recorded rotation vectors (with --trajectories)")
    p.add_argument("--atlas-dir", metavar="DIR", default=None,
                   help="atlas folder (default: $DPMT_ATLAS_DIR or <repo>/../shared/data/crl-fetal-atlas)")
    p.add_argument("--init-range", type=float, default=INIT_RANGE_DEG, metavar="DEG",
                   help="initial Euler angles uniform in +-DEG (the protocol uses 60)")
    p.add_argument("--motion-range", type=float, default=MOTION_RANGE_DEG, metavar="DEG",
                   help="spline control values uniform in +-DEG (synthetic motion; the protocol uses 30)")
    p.add_argument("--batch", type=int, default=32, metavar="B", help="sequences rendered per batch")
    p.add_argument("--input-pixel-mm", type=float, default=None, metavar="P",
                   help="simulate physical slices with P mm pixels (160 mm field of view, with "
                        "their brain masks) and preprocess them in the engine, instead of rendering "
                        "the model's canvas directly (scanner-resolution input)")
    p.add_argument("--resample", choices=["engine", "plain"], default="engine",
                   help="with --input-pixel-mm: the engine's box-prefiltered resampling (default), "
                        "or plain bilinear without prefilter (the reference's, for comparison)")
    p.add_argument("--precision", choices=["fp32", "bf16w", "int8w", "bf16"], default="fp32",
                   help="engine arithmetic (bf16w, int8w: bf16- and int8-stored matrices, any CPU; "
                        "bf16 needs AVX512-BF16)")
    p.add_argument("--ridge-weeks", type=int, nargs="*", default=list(RIDGE_FIT_WEEKS), metavar="W",
                   help="atlas weeks whose engine estimates fit the ridge predictor (none: no ridge baseline); "
                        "keep them out of the held-out weeks")
    p.add_argument("--ridge-per-speed", type=int, default=RIDGE_FIT_PER_SPEED, metavar="N",
                   help="fit windows per speed per ridge week")
    p.add_argument("--volume", nargs=2, action="append", metavar=("IMAGE", "MASK"), default=None,
                   help="evaluate on this brain volume and mask of your own (NIfTI, checked as for training) "
                        "instead of the atlas weeks; repeat for more; numbered 1000, 1001, ... where a week "
                        "number would be")
    p.add_argument("--ridge-volume", nargs=2, action="append", metavar=("IMAGE", "MASK"), default=None,
                   help="with --volume: fit the ridge predictor on this volume of your own (neither trained on "
                        "nor evaluated); none: no ridge baseline")
    p.add_argument("--quick", action="store_true",
                   help="tiny run for tests and smoke runs: first week only, 2 sequences per speed, "
                        "probe on 1")
    return p


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows a default only where there is one to show (not None or False) and the help text
    does not already state it."""

    def _get_help_string(self, action):
        if action.default in (None, False) or "default" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


def _output_folder(args):
    """--out, or out/eval/<model name> in the repository; shipped reports need --force."""
    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    out = args.out or os.path.join(repo, "out", "eval", os.path.splitext(os.path.basename(args.model))[0])
    shipped = os.path.join(repo, "models") + os.sep
    if (os.path.abspath(out) + os.sep).startswith(shipped) and \
            os.path.exists(os.path.join(out, "metrics.json")) and not args.force:
        raise EvaluationError(f"{out} holds a shipped evaluation report (models/); give another --out, "
                              f"or --force to replace it")
    return out


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    weeks, per_speed, probe = args.weeks, args.per_speed, args.probe_per_speed
    ridge_weeks, ridge_n = args.ridge_weeks, args.ridge_per_speed
    if args.quick:
        weeks, per_speed, probe = weeks[:1], min(per_speed, 2), min(probe, 1)
        ridge_weeks, ridge_n = ridge_weeks[:1], min(ridge_n, 2)
    if args.ridge_volume and not args.volume:
        print(f"{PROG}: error: --ridge-volume goes with --volume", file=sys.stderr)
        return 1
    if set(ridge_weeks) & set(weeks) and not args.volume:
        print(f"{PROG}: error: --ridge-weeks {sorted(set(ridge_weeks) & set(weeks))} are also evaluated; the ridge "
              f"predictor must not be fitted on held-out weeks", file=sys.stderr)
        return 1
    if args.batch < 1:
        print(f"{PROG}: error: --batch must be >= 1", file=sys.stderr)
        return 1
    try:
        out_dir = _output_folder(args)
        ev = evaluate(args.model, weeks=weeks, per_speed=per_speed, probe_per_speed=probe,
                      seed=args.seed, trajectories=args.trajectories, amplitude=args.amplitude,
                      atlas_dir=args.atlas_dir, batch=args.batch, init_range_deg=args.init_range,
                      motion_range_deg=args.motion_range, precision=args.precision,
                      input_pixel_mm=args.input_pixel_mm, resample=args.resample, ridge_weeks=ridge_weeks,
                      ridge_per_speed=ridge_n, own_volumes=args.volume, own_ridge_volumes=args.ridge_volume)
        out = write_outputs(ev, out_dir)
    except (EvaluationError, FileNotFoundError, ImportError, ValueError, OSError, RuntimeError) as e:
        msg = str(e).replace("\n", " ")
        print(f"{PROG}: error: {msg}", file=sys.stderr)
        return 1
    m = ev.metrics
    progress_line(f"est {m['est_deg']:.2f} deg, OSP {m['osp_deg']:.2f} deg, MSP {m['msp_deg']:.2f} deg "
              f"(zero velocity {m['zero_velocity_msp_deg']:.2f}, AR {m['ar_msp_deg']:.2f}"
              + (f", ridge {m['ridge_msp_deg']:.2f}" if "ridge_msp_deg" in m else "") + "), "
              f"z MAE {m['z_mae_mm']:.2f} mm over {m['n_sequences']} sequences")
    progress_line(f"wall time {m['wall_time_s']:.1f} s (simulation {m['timing_s']['simulation']:.1f} s, "
              f"engine+metrics {m['timing_s']['engine_and_metrics']:.1f} s); wrote {os.path.relpath(out)}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
