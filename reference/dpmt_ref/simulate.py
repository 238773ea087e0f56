# SPDX-License-Identifier: Apache-2.0
"""Command-line simulator: writes one acquisition (docs/DESIGN.md section 6).

    cd reference && /usr/bin/python3 -m dpmt_ref.simulate --colin27 --out /tmp/acq --seed 1

Outputs in --out (with --ismrmrd also stack.h5 and mask.h5, the same slices as ISMRMRD
images; truth_world.csv: t,wrx,wry,wrz,cx,cy,cz, the world poses and brain centre):
  stack.nii.gz  (n, n, N) float32 slices as acquired, in acquisition order, data[a, b, t]:
                n = fov / pixel pixels of --pixel-mm (default 128 / --size) over a --fov
                (default 128 mm) square centred on the projection of the brain centre, not
                centred on the slice's mask and not masked (the engine does both);
                affine maps voxel (a, b, t) to the world point of that pixel in the
                unrotated scanner frame (columns d*e_u, d*e_v, gap*n), zooms (d, d, gap)
  mask.nii.gz   (n, n, N) uint8 brain mask of every slice (1 = brain), same grid: what a
                per-slice brain extraction gives (empty for a lost slice); `dpmt track --mask`
  truth.csv     header t,rx,ry,rz,z; one row per timestep t = 0 .. N+M-1
                (angle-axis radians; z = s_t mm, the slice offset from the brain centre, as
                dpmt track writes it: the network's own target is s_t + 64)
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
        description="Simulate a moving-brain 2D slice acquisition (dpmt docs/DESIGN.md sections 3 and 6) "
                    "and write stack.nii.gz + truth.csv (+ meta.json).",
        epilog="Conventions: R_t = R_mov(t) R_init (anatomy rotation about the mask centroid); "
               "R_init and R_mov use scipy Euler 'xyz' (extrinsic) in degrees; pose = angle-axis "
               "of R_t in radians and z = s_t mm with s_t = s0 + t*gap (dpmt track's convention). See reference/SIMULATOR.md.",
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
    p.add_argument("--pixel-mm", metavar="P", type=float, default=None,
                   help="pixel size of the written stack (default: 128 / --size, the model canvas's)")
    p.add_argument("--fov", metavar="MM", type=float, default=128.0,
                   help="field of view of the written stack (square, mm)")
    p.add_argument("--fov-shift", metavar=("DU", "DV"), type=float, nargs=2, default=(0.0, 0.0),
                   help="move the field of view's centre from the brain centre's projection by DU, DV mm "
                        "along the slice axes (an off-centre brain)")
    p.add_argument("--storage", choices=STORAGES, default="canonical",
                   help="in-plane storage of the written stack (flips and swaps of its first two axes; the "
                        "affine keeps every voxel's world position)")
    p.add_argument("--scene-rotation", metavar=("RX", "RY", "RZ"), type=float, nargs=3, default=None,
                   help="rotate the whole scene (anatomy and slice planes) by these Euler angles (degrees, "
                        "scipy 'xyz'): same voxels, affine G A; world truth in truth_world.csv")
    p.add_argument("--ismrmrd", action="store_true",
                   help="also write stack.h5 and mask.h5: the slices as ISMRMRD images with their geometry "
                        "(LPS), stored in reverse acquisition order with time stamps")
    p.add_argument("--scale", metavar="F", type=float, default=1.0,
                   help="scale the anatomy about its centre (e.g. 0.55 brings an adult brain to "
                        "about fetal week 30 size)")
    p.add_argument("--contrast", choices=["native", "t2like"], default="native",
                   help="t2like: remap a T1-weighted volume's intensities to a T2-like contrast "
                        "(CSF bright, cortex dark; simulator.T2LIKE_KNOTS)")
    return p


STORAGES = ("canonical", "flip_i", "flip_j", "flip_ij", "swap", "swap_flip_i", "swap_flip_j", "swap_flip_ij")


def _stack_affine(seq: sim.SimulatedSequence, pixel_mm: float, n_pixels: int, shift_mm=(0.0, 0.0)) -> np.ndarray:
    n, eu, ev = sim.plane_axes(seq.normal)
    d, S = pixel_mm, n_pixels
    A = np.eye(4)
    A[:3, 0] = d * eu
    A[:3, 1] = d * ev
    A[:3, 2] = seq.gap * n
    A[:3, 3] = (seq.centre + (0.5 - S / 2.0) * d * (eu + ev) + seq.s0 * n
                + shift_mm[0] * eu + shift_mm[1] * ev)
    return A


def reorient_storage(data: np.ndarray, affine: np.ndarray, storage: str):
    """The same stack stored another way (one of STORAGES: the first two axes flipped and/or
    swapped, slice axis kept), with the affine that says so: every voxel keeps its world
    position. Returns (data, affine)."""
    if storage not in STORAGES:
        raise ValueError(f"storage must be one of {STORAGES}, got {storage!r}")
    d, A = np.asarray(data), np.asarray(affine, np.float64).copy()
    if storage.startswith("swap"):
        d = np.swapaxes(d, 0, 1)
        A[:, [0, 1]] = A[:, [1, 0]]
    for axis, flag in ((0, "i"), (1, "j")):
        if storage.endswith("flip_" + flag) or storage.endswith("flip_ij"):
            d = np.flip(d, axis)
            A[:3, 3] += (d.shape[axis] - 1) * A[:3, axis]  # new index 0 = old index n - 1
            A[:3, axis] = -A[:3, axis]
    return np.ascontiguousarray(d), A


def _write_nifti(seq, data, mdata, aff, pixel, paths):
    """stack.nii.gz and mask.nii.gz with the affine as both qform and sform."""
    import nibabel as nib
    img = nib.Nifti1Image(data, aff)
    mimg = nib.Nifti1Image(mdata, aff)
    for im in (img, mimg):
        im.header.set_zooms((pixel, pixel, seq.gap))
        im.header.set_xyzt_units("mm", "sec")
        im.set_qform(aff, code=1)
        im.set_sform(aff, code=1)
    speed = "rec" if seq.speed is None else f"K{seq.speed}"
    img.header["descrip"] = (f"dpmt sim {seq.normal} S{seq.size} gap{seq.gap:g} {speed} "
                             f"n{seq.n_est}+{seq.n_pred}")[:79]
    mimg.header["descrip"] = b"dpmt sim brain mask"
    nib.save(img, str(paths["stack"]))
    nib.save(mimg, str(paths["mask"]))


def _write_truth(seq, G, paths):
    """truth.csv (the model's poses) and truth_world.csv (world rotations G R_t and the centre
    G c); returns the world centre."""
    with open(paths["truth"], "w") as f:
        f.write("t,rx,ry,rz,z\n")
        # z as the engine publishes it: the plain offset s_t (the network's target is s_t + Z_OFFSET_MM)
        for t, ((rx, ry, rz), s) in enumerate(zip(seq.poses[:, :3].astype(np.float64), seq.offsets)):
            f.write(f"{t},{rx:.9g},{ry:.9g},{rz:.9g},{s:.9g}\n")
    from .geometry import matrix_to_rotvec
    world_rot = matrix_to_rotvec(G[None] @ seq.rotations)
    world_centre = G @ seq.centre
    with open(paths["truth_world"], "w") as f:
        f.write("t,wrx,wry,wrz,cx,cy,cz\n")
        for t, (wx, wy, wz) in enumerate(world_rot):
            f.write(f"{t},{wx:.9g},{wy:.9g},{wz:.9g},{world_centre[0]:.9g},{world_centre[1]:.9g},"
                    f"{world_centre[2]:.9g}\n")
    return world_centre


def write_acquisition(seq: sim.SimulatedSequence, out_dir, meta: dict | None = None, *,
                      volume: sim.Volume, pixel_mm: float | None = None, fov_mm: float = 128.0,
                      fov_shift_mm=(0.0, 0.0), storage: str = "canonical", scene_rotation=None,
                      ismrmrd: bool = False) -> dict:
    """Write stack.nii.gz, mask.nii.gz, truth.csv, truth_world.csv and meta.json for ``seq``
    (the acquisition of ``volume``, re-rendered as a scanner acquires it:
    :func:`simulator.render_acquisition`); returns the paths.

    ``fov_shift_mm``: the field of view's centre moved from the projection of the brain centre
    (along e_u, e_v; an off-centre brain). ``storage``: the in-plane storage (STORAGES; same
    world geometry). ``scene_rotation``: a 3 x 3 rotation G applied to the whole scene (the
    same voxels with the affine G A: an oblique acquisition of an equally rotated anatomy), so
    the world poses are G R_t and the centre G c. ``ismrmrd``: also write stack.h5 and mask.h5,
    the same slices as ISMRMRD images with their geometry in LPS (:mod:`dpmt_ref.ismrmrd_io`;
    time stamps 1.5 s apart in 2.5 ms ticks, stored in the file in reverse acquisition order so
    that a reader must order them by time stamp)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pixel = seq.pixel_mm if pixel_mm is None else float(pixel_mm)
    shift = tuple(float(v) for v in fov_shift_mm)
    G = np.eye(3) if scene_rotation is None else np.asarray(scene_rotation, np.float64)
    if G.shape != (3, 3) or not np.allclose(G.T @ G, np.eye(3), atol=1e-9) or np.linalg.det(G) < 0:
        raise ValueError("scene_rotation must be a 3 x 3 rotation matrix")
    imgs, masks = sim.render_acquisition(volume, seq.rotations[:seq.n_est], seq.offsets[:seq.n_est],
                                         pixel, fov_mm, seq.normal, shift)
    for t in seq.lost:
        if t < seq.n_est:
            imgs[t] = 0.0
            masks[t] = False
    npx = imgs.shape[-1]
    data = np.ascontiguousarray(np.transpose(imgs, (1, 2, 0)), dtype=np.float32)  # (n, n, N)
    mdata = np.ascontiguousarray(np.transpose(masks, (1, 2, 0)), dtype=np.uint8)
    aff = _stack_affine(seq, pixel, npx, shift)
    data, aff_s = reorient_storage(data, aff, storage)
    mdata, _ = reorient_storage(mdata, aff, storage)
    G4 = np.eye(4)
    G4[:3, :3] = G
    aff = G4 @ aff_s
    paths = {"stack": out / "stack.nii.gz", "mask": out / "mask.nii.gz", "truth": out / "truth.csv",
             "truth_world": out / "truth_world.csv", "meta": out / "meta.json"}
    _write_nifti(seq, data, mdata, aff, pixel, paths)
    if ismrmrd:
        from . import ismrmrd_io
        rev = list(range(data.shape[2]))[::-1]
        paths["stack_h5"], paths["mask_h5"] = out / "stack.h5", out / "mask.h5"
        ismrmrd_io.write_stack(paths["stack_h5"], data, aff, seq.gap, file_order=rev)
        ismrmrd_io.write_stack(paths["mask_h5"], mdata.astype(np.float32), aff, seq.gap, file_order=rev)
    world_centre = _write_truth(seq, G, paths)
    m = {"n_est": seq.n_est, "n_pred": seq.n_pred, "size": seq.size, "pixel_mm": pixel,
         "fov_mm": npx * pixel, "stack_pixels": npx,
         "gap_mm": seq.gap, "normal": seq.normal, "s0_mm": seq.s0, "speed": seq.speed,
         "lost": list(seq.lost), "centre_mm": seq.centre.tolist(),
         "init_euler_deg_xyz": np.asarray(seq.init_euler_deg).tolist(),
         "trajectory_start": seq.trajectory_start, "fov_shift_mm": list(shift), "storage": storage,
         "scene_rotation": G.tolist(), "brain_centre_world_mm": world_centre.tolist()}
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
        if args.contrast == "t2like":
            vol = vol.remapped(*sim.T2LIKE_KNOTS)
            source += ", T2-like contrast"
        if args.scale != 1.0:
            vol = vol.rescaled(args.scale)
            source += f", scaled x{args.scale:g}"
        if args.pixel_mm is not None and not 0.05 <= args.pixel_mm <= 10:
            raise ValueError("--pixel-mm must be in [0.05, 10] mm")
        if not 8 <= args.fov <= 1000:
            raise ValueError("--fov must be in [8, 1000] mm")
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
            "init_range_deg": args.init_range, "motion_range_deg": args.motion_range,
            "scale": args.scale, "contrast": args.contrast},
            volume=vol, pixel_mm=args.pixel_mm, fov_mm=args.fov, fov_shift_mm=args.fov_shift,
            storage=args.storage, ismrmrd=args.ismrmrd,
            scene_rotation=(None if args.scene_rotation is None
                            else sim.euler_to_matrix(np.asarray(args.scene_rotation, np.float64))))
    except (OSError, ValueError) as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 1
    px = args.pixel_mm if args.pixel_mm is not None else seq.pixel_mm
    npx = int(round(args.fov / px))
    print(f"{PROG}: {source}: {seq.n_est} slices {npx}x{npx} "
          f"({px:g} mm), {seq.n_est + seq.n_pred} timesteps, speed "
          f"{'recorded' if seq.speed is None else seq.speed}, lost {list(seq.lost) or 'none'}")
    for k in ("stack", "mask", "stack_h5", "mask_h5", "truth", "truth_world", "meta"):
        if k in paths:
            print(f"wrote {paths[k]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
