# SPDX-License-Identifier: Apache-2.0
"""Training and evaluating on your own brain volumes instead of the atlas (reference/TRAINING.md,
"Training on your own data").

A volume is a 3-D NIfTI image of one fetal brain (for example a NiftyMIC or SVRTK
reconstruction) with its brain mask on the same grid. Each is checked before any training
starts, with an error that names the file and the problem:

- both files exist and nibabel reads them; 3-D (a 4-D file with one volume is taken as 3-D);
- orientation: the header has one (sform or qform code set; without it "coronal" has no
  meaning), and its affine is not singular or sheared;
- spacing: every voxel side in 0.2..3 mm (a side in metres, or a volume too coarse for 2 mm
  canvases, is refused);
- mask agreement: the same shape and affine as the image, not empty, and a brain-sized extent
  (its longest side 20..200 mm).

The simulator then renders the volume as it renders the atlas (reoriented to RAS with
``nib.as_closest_canonical``; the mask's centroid is the brain centre).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import List, Sequence

import nibabel as nib
import numpy as np

from .volume import Volume

SPACING_MM = (0.2, 3.0)
EXTENT_MM = (20.0, 200.0)


class VolumeError(ValueError):
    """A volume or mask that cannot be trained or evaluated on; the message names the file."""


def _header(path: Path, what: str):
    """The image's header (no voxels read); 3-D, or 4-D with one volume."""
    if not path.is_file():
        raise VolumeError(f"{what} {path}: no such file")
    try:
        img = nib.load(str(path))
    except Exception as e:  # noqa: BLE001 - nibabel raises many kinds
        raise VolumeError(f"{what} {path}: not a readable NIfTI image ({e})") from e
    shape = img.shape[:3] if len(img.shape) == 4 and img.shape[3] == 1 else img.shape
    if len(shape) != 3:
        raise VolumeError(f"{what} {path}: expected a 3-D volume, got shape {img.shape}")
    return img, shape


def _check_geometry(path: Path, img) -> np.ndarray:
    hdr = img.header
    codes = (int(hdr["sform_code"]), int(hdr["qform_code"])) if "sform_code" in hdr else (1, 1)
    if codes == (0, 0):
        raise VolumeError(f"{path}: the header has no orientation (sform and qform codes are 0), so "
                          "the anatomy's axes are unknown; set them with the tool that wrote it")
    A = np.asarray(img.affine, np.float64)
    M = A[:3, :3]
    sizes = np.linalg.norm(M, axis=0)
    if not np.all(np.isfinite(A)) or abs(np.linalg.det(M)) < 1e-9 or np.any(sizes <= 0):
        raise VolumeError(f"{path}: singular or non-finite affine {A.tolist()}")
    cos = (M.T @ M) / np.outer(sizes, sizes)
    if np.max(np.abs(cos - np.eye(3))) > 1e-3:
        raise VolumeError(f"{path}: the affine is sheared (its voxel axes are not orthogonal)")
    lo, hi = SPACING_MM
    if np.any(sizes < lo) or np.any(sizes > hi):
        raise VolumeError(f"{path}: voxel sides {np.round(sizes, 4).tolist()} mm; each must be in {lo}..{hi} mm "
                          "(a header in metres, or a volume too coarse to render 2 mm canvases from?)")
    return A


def load_volume(image, mask, base_dir=None) -> Volume:
    """The checked volume of ``image`` with brain mask ``mask`` (paths relative to
    ``base_dir`` when not absolute), read by :meth:`Volume.load`. Raises VolumeError."""
    base = Path(base_dir) if base_dir is not None else Path.cwd()
    ip, mp = (Path(p) if os.path.isabs(str(p)) else base / p for p in (image, mask))
    img, shape = _header(ip, "image")
    mimg, mshape = _header(mp, "mask")
    A = _check_geometry(ip, img)
    if mshape != shape:
        raise VolumeError(f"mask {mp}: shape {mshape} differs from the image's {shape}")
    if np.max(np.abs(np.asarray(mimg.affine, np.float64) - A)) > 1e-3 * float(np.min(np.linalg.norm(A[:3, :3], axis=0))):
        raise VolumeError(f"mask {mp}: its affine differs from the image's: not the same grid")
    try:
        vol = Volume.load(ip, mp)  # reoriented to RAS, mask > 0.5; non-finite voxels and an empty mask refused
    except (ValueError, OSError) as e:
        raise VolumeError(f"{ip}: {e}") from e
    extent = vol._hi - vol._lo + np.linalg.norm(vol.affine[:3, :3], axis=0)  # voxel centres -> edges
    lo, hi = EXTENT_MM
    if not lo <= float(extent.max()) <= hi:
        raise VolumeError(f"mask {mp}: the brain spans {np.round(extent, 1).tolist()} mm; its longest side must be "
                          f"in {lo:g}..{hi:g} mm for a fetal brain (is it the brain's mask, on this image?)")
    return vol


def load_volumes(specs: Sequence, base_dir=None, what: str = "volumes") -> List[Volume]:
    """Volumes of a config's list of {"image": PATH, "mask": PATH} (or [IMAGE, MASK] pairs)."""
    out = []
    for i, s in enumerate(specs):
        if isinstance(s, dict) and set(s) == {"image", "mask"}:
            image, mask = s["image"], s["mask"]
        elif isinstance(s, (list, tuple)) and len(s) == 2:
            image, mask = s
        else:
            raise VolumeError(f"{what}[{i}]: expected {{\"image\": PATH, \"mask\": PATH}}, got {s!r}")
        out.append(load_volume(image, mask, base_dir))
    return out


def write_example(out_dir, template=None) -> list:
    """Example volumes "of your own" for a smoke run, from Debian's mricron-data Colin27 brain
    (brain-extracted, so its mask is its non-zero voxels): the brain as it is (1 mm voxels) and
    shrunk to 0.6 mm voxels (a fetal brain's size), each with its mask. Returns the
    (image, mask) paths. Not the atlas: nothing here is derived from it."""
    from .volume import COLIN27_PATH
    src = Path(template or COLIN27_PATH)
    if not src.is_file():
        raise VolumeError(f"{src}: the Colin27 template is missing (apt-get install mricron-data)")
    img = nib.as_closest_canonical(nib.load(str(src)))
    data = np.asanyarray(img.dataobj).astype(np.float32)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, scale in (("colin_1mm", 1.0), ("colin_0.6mm", 0.6)):
        A = img.affine.copy()
        A[:3, :3] *= scale
        A[:3, 3] *= scale
        ip, mp = out / f"{name}.nii.gz", out / f"{name}_mask.nii.gz"
        nib.save(nib.Nifti1Image(data, A), str(ip))
        nib.save(nib.Nifti1Image((data > 0).astype(np.uint8), A), str(mp))
        paths.append((str(ip), str(mp)))
    return paths


def main(argv=None) -> int:
    import argparse
    import sys
    ap = argparse.ArgumentParser(prog="dpmt_ref.own_volumes", description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", nargs=2, action="append", metavar=("IMAGE", "MASK"), default=[],
                    help="check a volume and its mask as the trainer will (repeat for more)")
    ap.add_argument("--example", metavar="DIR", help="write the example volumes of configs/own_data_smoke.json")
    args = ap.parse_args(argv)
    try:
        if args.example:
            for ip, mp in write_example(args.example):
                print(f"wrote {ip} and {mp}")
        for ip, mp in args.check:
            v = load_volume(ip, mp)
            print(f"{ip}: ok ({v.mask_voxels} brain voxels, centre {np.round(v.centre, 1).tolist()} mm)")
    except VolumeError as e:
        print(f"dpmt_ref.own_volumes: error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
