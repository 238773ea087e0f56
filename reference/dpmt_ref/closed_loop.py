"""Closed-loop next-slice prescription, simulated: each slice is acquired on the plane the
tracker prescribed after the previous slice, and compared with the fixed plan.

    cd reference && /usr/bin/python3 -m dpmt_ref.closed_loop \
        --model ../models/dpmt-fetal64m/dpmt-fetal64m.dpmt --out ../out/closed_loop

The plan is the simulator's acquisition: coronal planes through the brain, offsets
s_t = s_0 + 5 t mm. The operator plans it on the anatomy as it lies at the first slice (the
reference pose R_0). While the fetus moves (rotation R_t about the brain centre), three ways of
acquiring slice t are compared on the same motion:

- fixed:      the planned plane P_t, as a scanner without tracking does;
- prescribed: after slice t - 1 the engine (through the Python binding) predicts the pose of
              acquisition t; dpmt.prescribe moves P_t by that prediction relative to the
              estimated reference pose (the estimate of slice 0), about the estimated brain
              centre; the simulator renders slice t on that plane of the moving anatomy, and
              the engine sees it in that plane's frame (its estimates are converted to world
              with that frame);
- oracle:     the same prescription from the true poses and centre (a check of the geometry:
              its error is zero up to rounding).

Beside them, "prescribed_open_loop": the planes that the fixed-plan run's own predictions
would have prescribed (not acquired; the engine saw only planned planes). It separates the
prediction's accuracy from what closing the loop does to the model's input: the model was
trained on parallel planes 5 mm apart, and prescribed planes turn with the estimated motion.

Errors, per acquired slice t >= 1, of the plane actually imaged against the planned
anatomical slice (P_t at the reference pose), both in the anatomy's own frame: orientation =
the angle between the two planes' normals (degrees); position = the through-plane distance at
the slice centre (mm). Written: closed_loop.json and closed_loop.md in --out.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from . import simulator as sim
from .geometry import rotvec_to_matrix, matrix_to_rotvec

PROG = "dpmt-closed-loop"
HELD_OUT = (26, 27, 28, 36, 37)
MODES = ("fixed", "prescribed", "oracle")
#: reported beside the modes: the planes the fixed-plan run's predictions would have prescribed
OPEN_LOOP = "prescribed_open_loop"


def _dpmt():
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    import dpmt
    return dpmt


def plane_errors(R_true, plane_centre, normal, R_ref, planned_centre, planned_normal, c):
    """(orientation deg, position mm) of the imaged plane against the planned anatomical slice,
    both mapped into the anatomy's canonical frame."""
    n_a = R_true.T @ normal
    m_a = R_ref.T @ planned_normal
    a0 = c + R_true.T @ (plane_centre - c)
    b0 = c + R_ref.T @ (planned_centre - c)
    cosang = min(1.0, abs(float(n_a @ m_a)))
    return float(np.degrees(np.arccos(cosang))), float(abs(m_a @ (a0 - b0)))


def run_sequence(model, vol, rng, n_slices=10, pixel_mm=2.0, fov_mm=128.0, normal="coronal", trajectory=None):
    """Errors per slice 1..n-1 for each mode (and the open-loop prescription), and the motion
    from the reference. ``trajectory``: recorded motion (simulator.load_trajectory), drawn at
    a random start; None for the synthetic motion."""
    dpmt = _dpmt()
    # The motion is drawn over 2 n timesteps and the first n acquired, as the model trains and is
    # evaluated (n_est + n_pred = 20): drawn over n alone its splines would run twice as fast.
    seq = sim.simulate_sequence(vol, rng, size=64, n_est=n_slices, n_pred=n_slices, centring="slice_mask", normal=normal,
                                trajectory=trajectory, trajectory_start=None if trajectory is not None else 0)
    R = seq.rotations[:n_slices]
    n_hat, e_u, e_v = sim.plane_axes(normal)
    c = vol.centre
    npx = int(round(fov_mm / pixel_mm))
    planned = [dpmt.SliceFrame(c + s * n_hat, e_u, np.cross(e_v, e_u), e_v) for s in seq.offsets[:n_slices]]
    out = {OPEN_LOOP: []}
    for mode in MODES:
        errs = []
        with model.session(horizon=1) as session:
            ref_rot = ref_c = None
            pred_world = None
            for t in range(n_slices):
                if t == 0 or mode == "fixed":
                    frame = planned[t]
                elif mode == "oracle":
                    frame = dpmt.prescribe(planned[t], matrix_to_rotvec(R[0]), matrix_to_rotvec(R[t]), c)
                else:
                    frame = dpmt.prescribe(planned[t], ref_rot, pred_world, ref_c)
                img, mask = sim.render_plane(vol, R[t], frame.centre_mm, frame.e_u, frame.e_v, pixel_mm, npx)
                r = session.push(img, pixel_mm, mask=mask)
                centre, lost = session.newest_canvas()
                world_rot, world_c = dpmt.pose_to_world(frame, centre, r.estimate)
                if t == 0:
                    ref_rot, ref_c = world_rot, world_c
                if mode == "fixed" and t >= 1:  # what this run's prediction for t would have prescribed
                    f = dpmt.prescribe(planned[t], ref_rot, pred_world, ref_c)
                    out[OPEN_LOOP].append(plane_errors(R[t], f.centre_mm, f.e_n, R[0], planned[t].centre_mm,
                                                       planned[t].e_n, c))
                pred_world, _ = dpmt.pose_to_world(frame, centre, r.predictions[0])
                session.advance()
                if t >= 1:
                    errs.append(plane_errors(R[t], frame.centre_mm, frame.e_n, R[0], planned[t].centre_mm,
                                             planned[t].e_n, c))
        out[mode] = np.array(errs)
    out[OPEN_LOOP] = np.array(out[OPEN_LOOP])
    motion = [float(np.degrees(np.linalg.norm(matrix_to_rotvec(R[t] @ R[0].T)))) for t in range(1, n_slices)]
    return out, np.array(motion)


def evaluate(model_path, weeks=HELD_OUT, per_week=4, seed=0, n_slices=10, trajectory=None):
    dpmt = _dpmt()
    traj = sim.load_trajectory(trajectory) if trajectory else None
    model = dpmt.Model(model_path)
    rng = np.random.default_rng(seed)
    acc = {m: [] for m in MODES + (OPEN_LOOP,)}
    motion = []
    for w in weeks:
        vol = sim.atlas_volume(w)
        for _ in range(per_week):
            errs, mot = run_sequence(model, vol, rng, n_slices, trajectory=traj)
            for m in MODES + (OPEN_LOOP,):
                acc[m].append(errs[m])
            motion.append(mot)
    res = {"model": str(model_path), "weeks": list(weeks), "sequences": len(motion), "slices_per_sequence": n_slices,
           "seed": seed, "motion": str(trajectory) if trajectory else "synthetic",
           "motion_from_reference_deg": {"mean": float(np.mean(motion)), "per_t": np.mean(motion, 0).tolist()}}
    for m in MODES + (OPEN_LOOP,):
        a = np.stack(acc[m])  # (sequences, t, 2)
        res[m] = {"orientation_deg": {"mean": float(a[..., 0].mean()), "median": float(np.median(a[..., 0])),
                                      "p90": float(np.percentile(a[..., 0], 90)),
                                      "per_t": a[..., 0].mean(0).tolist()},
                  "position_mm": {"mean": float(a[..., 1].mean()), "median": float(np.median(a[..., 1])),
                                  "p90": float(np.percentile(a[..., 1], 90)), "per_t": a[..., 1].mean(0).tolist()}}
    return res


def report(res) -> str:
    lines = [f"# Closed-loop prescription ({res['sequences']} sequences, weeks {res['weeks']}, "
             f"{res['slices_per_sequence']} slices each)", "",
             f"Model `{res['model']}`, {res['motion']} motion. Motion of the anatomy from the reference pose: "
             f"{res['motion_from_reference_deg']['mean']:.1f} degrees mean over slices 1..9.", "",
             "| acquisition | orientation error (deg) mean / median / p90 | position error (mm) mean / median / p90 |",
             "|---|---|---|"]
    for m in MODES + (OPEN_LOOP,):
        o, p = res[m]["orientation_deg"], res[m]["position_mm"]
        lines.append(f"| {m} | {o['mean']:.2f} / {o['median']:.2f} / {o['p90']:.2f} | "
                     f"{p['mean']:.2f} / {p['median']:.2f} / {p['p90']:.2f} |")
    lines += ["", "Per slice t (mean orientation error, deg): " + "; ".join(
        f"t={t + 1}: fixed {f:.1f}, prescribed {q:.1f}" for t, (f, q) in
        enumerate(zip(res["fixed"]["orientation_deg"]["per_t"], res["prescribed"]["orientation_deg"]["per_t"])))]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--model", required=True, help=".dpmt model (slice_mask centring)")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--weeks", type=int, nargs="+", default=list(HELD_OUT), help="atlas weeks")
    ap.add_argument("--per-week", type=int, default=4, help="sequences per week")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--trajectory", metavar="CSV", default=None,
                    help="recorded motion (t,rx,ry,rz per timestep; dpmt_ref.recorded_motion writes one) "
                         "instead of the synthetic motion, each sequence from a random start")
    args = ap.parse_args(argv)
    try:
        if args.per_week < 1:
            raise ValueError("--per-week must be at least 1")
        t0 = time.time()
        res = evaluate(args.model, args.weeks, args.per_week, args.seed, trajectory=args.trajectory)
        res["seconds"] = round(time.time() - t0, 1)
    except Exception as e:  # noqa: BLE001 - one line for any failure
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 1
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "closed_loop.json").write_text(json.dumps(res, indent=2) + "\n")
    md = report(res)
    (out / "closed_loop.md").write_text(md)
    print(md, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
