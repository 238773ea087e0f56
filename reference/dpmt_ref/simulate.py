"""Command-line simulator: writes one acquisition (DESIGN.md section 6).

    cd reference && /usr/bin/python3 -m dpmt_ref.simulate --colin27 --out /tmp/acq --seed 1

Outputs in --out:
  stack.nii.gz  (S, S, N) float32 raw slices in acquisition order, data[a, b, t];
                affine maps voxel (a, b, t) to the world point of that pixel in the
                unrotated scanner frame (columns d*e_u, d*e_v, gap*n), zooms (d, d, gap)
  truth.csv     header t,rx,ry,rz,z; one row per timestep t = 0 .. N+M-1
                (angle-axis radians, z = s_t + 64 mm)
  meta.json     simulation parameters (seed, speed, s0, centre, lost, ...)
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from . import simulator as sim

PROG = "dpmt-simulate"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Simulate a moving-brain 2D slice acquisition (dpmt DESIGN.md sections 3 and 6) "
                    "and write stack.nii.gz + truth.csv (+ meta.json).",
        epilog="Conventions: R_t = R_mov(t) R_init (anatomy rotation about the mask centroid); "
               "R_init and R_mov use scipy Euler 'xyz' (extrinsic) in degrees; pose = angle-axis "
               "of R_t in radians and z = s_t + 64 mm with s_t = s0 + t*gap. See reference/SIMULATOR.md.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--volume", metavar="PATH", help="brain-extracted NIfTI volume")
    src.add_argument("--atlas-week", metavar="N", type=int,
                     help="CRL fetal atlas week (21-37), read from --atlas-dir")
    src.add_argument("--colin27", action="store_true",
                     help=f"Debian mricron-data Colin27 template ({sim.COLIN27_PATH}), mask = data > 0")
    p.add_argument("--mask", metavar="PATH", help="brain mask for --volume (> 0.5); default: data > 0")
    p.add_argument("--atlas-dir", metavar="DIR", default=None,
                   help="atlas folder (default: $DPMT_ATLAS_DIR or <repo>/../shared/data/crl-fetal-atlas)")
    p.add_argument("--out", metavar="DIR", required=True, help="output folder (created if needed)")
    p.add_argument("--seed", type=int, default=0, help="random seed (numpy default_rng)")
    p.add_argument("--speed", metavar="K", type=int, default=None,
                   help="spline control points K (4..8 in the paper; more = faster motion); "
                        "default: drawn as round(N(6.4, 1.36)) clipped to [4, 8]")
    p.add_argument("--slices", metavar="N", type=int, default=10, help="estimation slices")
    p.add_argument("--horizon", metavar="M", type=int, default=10, help="prediction timesteps")
    p.add_argument("--size", metavar="S", type=int, default=128,
                   help="canvas size in pixels (128 mm field of view, pixel 128/S mm)")
    p.add_argument("--lost", metavar="T", type=int, action="append", default=[],
                   help="timestep whose slice is wiped to all zero (repeatable)")
    p.add_argument("--trajectory", metavar="CSV",
                   help="recorded motion: CSV with header t,rx,ry,rz (angle-axis radians per timestep)")
    p.add_argument("--trajectory-start", metavar="ROW", type=int, default=0,
                   help="first trajectory row used (-1: random)")
    p.add_argument("--amplitude", metavar="A", type=float, default=1.0,
                   help="scale of the recorded rotation vectors")
    p.add_argument("--normal", choices=sorted(sim.PLANES), default="coronal", help="slice normal")
    p.add_argument("--gap", metavar="MM", type=float, default=sim.DEFAULT_GAP_MM,
                   help="offset between consecutive acquisitions (mm)")
    p.add_argument("--init-range", metavar="DEG", type=float, default=60.0,
                   help="initial Euler angles uniform in +-DEG")
    p.add_argument("--motion-range", metavar="DEG", type=float, default=30.0,
                   help="motion spline control values uniform in +-DEG")
    p.add_argument("--s0", metavar="MM", type=float, default=None,
                   help="fixed offset of the first slice from the centre (default: drawn)")
    return p


def _stack_affine(seq: sim.SimulatedSequence) -> np.ndarray:
    n, eu, ev = sim.plane_axes(seq.normal)
    d, S = seq.pixel_mm, seq.size
    A = np.eye(4)
    A[:3, 0] = d * eu
    A[:3, 1] = d * ev
    A[:3, 2] = seq.gap * n
    A[:3, 3] = seq.centre + (0.5 - S / 2.0) * d * (eu + ev) + seq.s0 * n
    return A


def write_acquisition(seq: sim.SimulatedSequence, out_dir, meta: dict | None = None) -> dict:
    """Write stack.nii.gz, truth.csv and meta.json for ``seq``; returns the paths."""
    import nibabel as nib
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = np.ascontiguousarray(np.transpose(seq.slices, (1, 2, 0)), dtype=np.float32)  # (S, S, N)
    img = nib.Nifti1Image(data, _stack_affine(seq))
    img.header.set_zooms((seq.pixel_mm, seq.pixel_mm, seq.gap))
    img.header.set_xyzt_units("mm", "sec")
    img.set_qform(img.affine, code=1)
    img.set_sform(img.affine, code=1)
    speed = "rec" if seq.speed is None else f"K{seq.speed}"
    img.header["descrip"] = (f"dpmt sim {seq.normal} S{seq.size} gap{seq.gap:g} {speed} "
                             f"n{seq.n_est}+{seq.n_pred}")[:79]
    paths = {"stack": out / "stack.nii.gz", "truth": out / "truth.csv", "meta": out / "meta.json"}
    nib.save(img, str(paths["stack"]))
    with open(paths["truth"], "w") as f:
        f.write("t,rx,ry,rz,z\n")
        for t, (rx, ry, rz, z) in enumerate(seq.poses.astype(np.float64)):
            f.write(f"{t},{rx:.9g},{ry:.9g},{rz:.9g},{z:.9g}\n")
    m = {"n_est": seq.n_est, "n_pred": seq.n_pred, "size": seq.size, "pixel_mm": seq.pixel_mm,
         "gap_mm": seq.gap, "normal": seq.normal, "s0_mm": seq.s0, "speed": seq.speed,
         "lost": list(seq.lost), "centre_mm": seq.centre.tolist(),
         "init_euler_deg_xyz": np.asarray(seq.init_euler_deg).tolist(),
         "trajectory_start": seq.trajectory_start}
    m.update(meta or {})
    with open(paths["meta"], "w") as f:
        json.dump(m, f, indent=2)
        f.write("\n")
    return paths


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.mask and not args.volume:
            raise ValueError("--mask needs --volume")
        if args.volume:
            vol = sim.Volume.load(args.volume, args.mask)
            source = str(args.volume)
        elif args.atlas_week is not None:
            vol = sim.atlas_volume(args.atlas_week, args.atlas_dir)
            source = f"CRL fetal atlas STA{args.atlas_week}"
        else:
            vol = sim.colin27_volume()
            source = "Colin27 ch2bet"
        if args.slices < 1 or args.horizon < 0:
            raise ValueError("--slices must be >= 1 and --horizon >= 0")
        if args.size < 2:
            raise ValueError("--size must be >= 2")
        traj = sim.load_trajectory(args.trajectory) if args.trajectory else None
        start = None if args.trajectory_start == -1 else args.trajectory_start
        rng = np.random.default_rng(args.seed)
        seq = sim.simulate_sequence(
            vol, rng, size=args.size, n_est=args.slices, n_pred=args.horizon, speed=args.speed,
            init_range_deg=args.init_range, motion_range_deg=args.motion_range, lost=args.lost,
            trajectory=traj, trajectory_start=start, amplitude=args.amplitude, normal=args.normal,
            gap=args.gap, s0=args.s0)
        paths = write_acquisition(seq, args.out, {
            "seed": args.seed, "source": source,
            "trajectory": args.trajectory, "amplitude": args.amplitude,
            "init_range_deg": args.init_range, "motion_range_deg": args.motion_range})
    except (OSError, ValueError) as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 1
    print(f"{PROG}: {source}: {seq.n_est} slices {seq.size}x{seq.size} "
          f"({seq.pixel_mm:g} mm), {seq.n_est + seq.n_pred} timesteps, speed "
          f"{'recorded' if seq.speed is None else seq.speed}, lost {list(seq.lost) or 'none'}")
    for k in ("stack", "truth", "meta"):
        print(f"wrote {paths[k]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
