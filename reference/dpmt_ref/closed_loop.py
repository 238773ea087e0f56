# SPDX-License-Identifier: Apache-2.0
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
the slice centre (mm). Beside them, the brain-centre error (mm, from the true centre) of each
slice of the fixed-plan run: the tracker's centre (the mask-area-weighted mean of the window's
slice centres) and the slice's own (its mask's centroid plus the estimated through-plane
offset). Written: closed_loop.json and closed_loop.md in --out.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from . import simulator as sim
from .geometry import matrix_to_rotvec

PROG = "dpmt-closed-loop"
HELD_OUT = (26, 27, 28, 36, 37)
#: reported beside the modes: the planes the fixed-plan run's predictions would have prescribed
OPEN_LOOP = "prescribed_open_loop"
#: brain-centre errors (mm) per slice 0..n-1 of the fixed-plan run: the tracker's centre (the
#: mask-area-weighted mean over the window) and each slice's own (mask centroid + z)
CENTRE, SLICE_CENTRE = "centre_error_mm", "slice_centre_error_mm"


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


def run_sequence(model, vol, rng, n_slices=10, pixel_mm=2.0, fov_mm=128.0, normal="coronal", trajectory=None,
                 gates=(None,), lost=None, policy=None):
    """Errors per slice 1..n-1 for each mode (and the open-loop prescription), and the motion
    from the reference. ``trajectory``: recorded motion (simulator.load_trajectory), drawn at
    a random start; None for the synthetic motion. ``gates``: the steered runs, one per gate
    (None: the tracker's defaults; the others with ``policy``, dpmt.Tracker keyword arguments
    such as persistence, ramp_deg, gate_anchors and reference, the defaults for the rest);
    ``lost``: the index of a slice acquired as lost (all zero)."""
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

    def errors(frame, t):
        return plane_errors(R[t], frame.centre_mm, frame.e_n, R[0], planned[t].centre_mm, planned[t].e_n, c)

    def acquire(tracker, frame, t):
        img, mask = sim.render_plane(vol, R[t], frame.centre_mm, frame.e_u, frame.e_v, pixel_mm, npx)
        if t == lost:
            img, mask = None, None
        return tracker.push(img, pixel_mm, mask=mask, frame=frame)

    out = {"fixed": [], OPEN_LOOP: [], "oracle": [], CENTRE: [], SLICE_CENTRE: []}
    # fixed plan; what its own predictions would have prescribed (open loop, never acquired)
    with dpmt.Tracker(model, gate_deg=0.0, persistence=1) as tracker:
        for t in range(n_slices):
            if t >= 1:
                out[OPEN_LOOP].append(errors(tracker.next_plane(planned[t]), t))
                out["fixed"].append(errors(planned[t], t))
            r = acquire(tracker, planned[t], t)
            out[CENTRE].append(float(np.linalg.norm(r.brain_centre_mm - c)))
            out[SLICE_CENTRE].append(float(np.linalg.norm(r.slice_centre_mm - c)))
    for t in range(1, n_slices):  # the prescription from the true poses and centre: zero up to rounding
        out["oracle"].append(errors(dpmt.prescribe(planned[t], matrix_to_rotvec(R[0]), matrix_to_rotvec(R[t]), c), t))
    for gate in gates:
        key = steered_key(gate)
        out[key], out[key + "_fraction"] = [], []
        kw = {} if gate is None else {**(policy or {}), "gate_deg": gate}
        with dpmt.Tracker(model, **kw) as tracker:
            for t in range(n_slices):
                frame = planned[t] if t == 0 else tracker.next_plane(planned[t])
                if t >= 1:
                    out[key].append(errors(frame, t))
                    out[key + "_fraction"].append(float(tracker.last_steered))
                acquire(tracker, frame, t)
    motion = [float(np.degrees(np.linalg.norm(matrix_to_rotvec(R[t] @ R[0].T)))) for t in range(1, n_slices)]
    return {k: np.array(v) for k, v in out.items()}, np.array(motion)


def steered_key(gate) -> str:
    """The result key of a steered run: "steered" (the tracker's default gate) or "steered_gate<G>"."""
    return "steered" if gate is None else f"steered_gate{gate:g}"


def _summary(a) -> dict:
    return {"orientation_deg": {"mean": float(a[..., 0].mean()), "median": float(np.median(a[..., 0])),
                                "p90": float(np.percentile(a[..., 0], 90)), "per_t": a[..., 0].mean(0).tolist()},
            "position_mm": {"mean": float(a[..., 1].mean()), "median": float(np.median(a[..., 1])),
                            "p90": float(np.percentile(a[..., 1], 90)), "per_t": a[..., 1].mean(0).tolist()}}


def _tracker_defaults(dpmt) -> dict:
    return {"gate_deg": dpmt.DEFAULT_GATE_DEG, "persistence": dpmt.DEFAULT_PERSISTENCE,
            "gate_anchors": dpmt.DEFAULT_GATE_ANCHORS, "ramp_deg": dpmt.DEFAULT_RAMP_DEG}


def _words(kw: dict) -> str:
    return ", ".join(f"{k} {v:g}" for k, v in kw.items())


def evaluate(model_path, weeks=HELD_OUT, per_week=4, seed=0, n_slices=10, trajectory=None, gates=(None,), lost=None,
             policy=None):
    dpmt = _dpmt()
    traj = sim.load_trajectory(trajectory) if trajectory else None
    model = dpmt.Model(model_path)
    rng = np.random.default_rng(seed)
    acc, motion = {}, []
    for w in weeks:
        vol = sim.atlas_volume(w)
        for _ in range(per_week):
            errs, mot = run_sequence(model, vol, rng, n_slices, trajectory=traj, gates=gates, lost=lost,
                                     policy=policy)
            for k, v in errs.items():
                acc.setdefault(k, []).append(v)
            motion.append(mot)
    res = {"model": str(model_path), "weeks": list(weeks), "sequences": len(motion), "slices_per_sequence": n_slices,
           "seed": seed, "motion": str(trajectory) if trajectory else "synthetic", "lost_slice": lost,
           "defaults": _tracker_defaults(dpmt), "policy": dict(policy or {}),
           "gates": [dpmt.DEFAULT_GATE_DEG if g is None else g for g in gates],
           "modes": ["fixed"] + [steered_key(g) for g in gates] + ["oracle", OPEN_LOOP],
           "motion_from_reference_deg": {"mean": float(np.mean(motion)), "per_t": np.mean(motion, 0).tolist()}}
    for k, v in acc.items():
        a = np.stack(v)
        if k.endswith("_fraction") or k in (CENTRE, SLICE_CENTRE):
            res[k] = {"mean": float(a.mean()), "per_t": a.mean(0).tolist()}
            if k in (CENTRE, SLICE_CENTRE):
                res[k].update(median=float(np.median(a)), p90=float(np.percentile(a, 90)))
        else:
            res[k] = _summary(a)
    fixed = res["fixed"]["orientation_deg"]["mean"]
    for g in gates:
        k = steered_key(g)
        res[k]["orientation_vs_fixed"] = res[k]["orientation_deg"]["mean"] / fixed if fixed > 0 else float("nan")
        res[k]["position_minus_fixed_mm"] = res[k]["position_mm"]["mean"] - res["fixed"]["position_mm"]["mean"]
    return res


def report(res) -> str:
    lines = [f"# Closed-loop prescription ({res['sequences']} sequences, weeks {res['weeks']}, "
             f"{res['slices_per_sequence']} slices each)", "",
             f"Model `{res['model']}`, {res['motion']} motion"
             + (f", slice {res['lost_slice']} lost" if res.get("lost_slice") is not None else "")
             + f". Motion of the anatomy from the reference pose: "
             f"{res['motion_from_reference_deg']['mean']:.1f} degrees mean over slices 1..9. Steered runs go "
             f"through dpmt.Tracker (`steered`: the defaults, {_words(res['defaults'])}; `steered_gate<G>`: gate G"
             + (f", {_words(res['policy'])}" if res["policy"] else "") + ", the defaults otherwise).", "",
             "| acquisition | orientation error (deg) mean / median / p90 | x fixed | position error (mm) mean / "
             "median / p90 | steered slices |", "|---|---|---|---|---|"]
    for m in res["modes"]:
        o, p = res[m]["orientation_deg"], res[m]["position_mm"]
        ratio = res[m].get("orientation_vs_fixed")
        frac = res.get(m + "_fraction")
        lines.append(f"| {m} | {o['mean']:.2f} / {o['median']:.2f} / {o['p90']:.2f} | "
                     f"{'' if ratio is None else f'{ratio:.2f}'} | {p['mean']:.2f} / {p['median']:.2f} / {p['p90']:.2f} | "
                     f"{'' if frac is None else '%.0f %%' % (100 * frac['mean'])} |")
    steered = [m for m in res["modes"] if m.startswith("steered")]
    if CENTRE in res:
        ce, se = res[CENTRE], res[SLICE_CENTRE]
        lines += ["", f"Brain centre error over slices 0..{res['slices_per_sequence'] - 1} of the fixed plan (mm, "
                      f"mean / median / p90): the tracker's {ce['mean']:.2f} / {ce['median']:.2f} / {ce['p90']:.2f}; "
                      f"one slice's own (mask centroid + z) {se['mean']:.2f} / {se['median']:.2f} / {se['p90']:.2f}. "
                      "Per slice, tracker / own: " + "; ".join(
                          f"t={t}: {a:.1f} / {b:.1f}" for t, (a, b) in enumerate(zip(ce["per_t"], se["per_t"])))]
    lines += ["", "Per slice t (mean orientation error, deg): " + "; ".join(
        f"t={t + 1}: fixed {f:.1f}, " + ", ".join(f"{m} {res[m]['orientation_deg']['per_t'][t]:.1f}" for m in steered)
        for t, f in enumerate(res["fixed"]["orientation_deg"]["per_t"]))]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--model", required=True, help=".dpmt model (slice_mask centring)")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--weeks", type=int, nargs="+", default=list(HELD_OUT), help="atlas weeks")
    ap.add_argument("--per-week", type=int, default=4, help="sequences per week")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--gates", type=float, nargs="*", default=None, metavar="DEG",
                    help="steered runs with these gates (degrees; 0: always steer), beside the tracker's default")
    ap.add_argument("--persistence", type=int, default=None, metavar="N",
                    help="estimates in a row beyond the gate before steering, for the --gates runs (default: the tracker's)")
    ap.add_argument("--ramp", type=float, default=None, metavar="DEG",
                    help="the soft gate's ramp for the --gates runs (degrees; 0: a hard gate; default: the tracker's)")
    ap.add_argument("--anchors", type=int, default=None, metavar="N",
                    help="for the --gates runs: the gate's anchors (the tracker's gate_anchors; default: the tracker's)")
    ap.add_argument("--reference", type=int, default=None, metavar="T",
                    help="for the --gates runs: the tracker's reference is the first slice not lost at or after T "
                         "(default: the tracker's, the first not lost)")
    ap.add_argument("--lost", type=int, default=None, metavar="T",
                    help="acquire slice T (1..n-1) as lost in every run")
    ap.add_argument("--trajectory", metavar="CSV", default=None,
                    help="recorded motion (t,rx,ry,rz per timestep; dpmt_ref.recorded_motion writes one) "
                         "instead of the synthetic motion, each sequence from a random start")
    args = ap.parse_args(argv)
    try:
        if args.per_week < 1:
            raise ValueError("--per-week must be at least 1")
        t0 = time.time()
        gates = (None,) + tuple(args.gates or ())
        if args.lost is not None and not 1 <= args.lost < 10:
            raise ValueError("--lost must be a slice index in 1..9")
        policy = {k: v for k, v in (("persistence", args.persistence), ("ramp_deg", args.ramp),
                                    ("gate_anchors", args.anchors), ("reference", args.reference)) if v is not None}
        res = evaluate(args.model, args.weeks, args.per_week, args.seed, trajectory=args.trajectory, gates=gates,
                       lost=args.lost, policy=policy)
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
