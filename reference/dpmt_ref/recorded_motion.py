# SPDX-License-Identifier: Apache-2.0
"""Real head-motion recordings as trajectory files for the evaluation's recorded-motion mode.

    cd reference && /usr/bin/python3 -m dpmt_ref.recorded_motion --out ../out/trajectories

Source: the FSL MCFLIRT motion parameters of a real fMRI run (365 volumes) that Debian's
python3-nipype package ships as test data (`nipype/testing/data/fsl_mcflirt_movpar.txt`,
Apache-2.0; columns: rotations about x, y, z in radians, then translations in mm). The
package is fetched with `apt-get download` (no installation, no root) unless it is installed
or `--movpar FILE` names the file; nothing of it is committed to this repository.

Written: `mcflirt_peak30.csv` (`t,rx,ry,rz`, one row per volume, t = volume index): the
recorded rotations scaled so that the largest rotation over the run is 30 degrees (fetal
motion is far larger than an adult's in a scanner; the paper likewise scaled volunteer head
motion). The small recorded angles are read as an angle-axis vector before scaling. The
scale factor is printed and written to `mcflirt_peak30.json`.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

PROG = "dpmt-recorded-motion"
MOVPAR = "nipype/testing/data/fsl_mcflirt_movpar.txt"
PEAK_DEG = 30.0


def _installed_movpar():
    for base in ("/usr/lib/python3/dist-packages", "/usr/local/lib/python3/dist-packages"):
        p = Path(base) / MOVPAR
        if p.is_file():
            return p
    return None


def _downloaded_movpar(workdir: Path) -> Path:
    try:
        r = subprocess.run(["apt-get", "download", "python3-nipype"], cwd=workdir,
                           capture_output=True, text=True, timeout=300)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise RuntimeError(f"cannot run apt-get download python3-nipype: {e}") from None
    debs = glob.glob(str(workdir / "python3-nipype_*.deb"))
    if r.returncode != 0 or not debs:
        raise RuntimeError("apt-get download python3-nipype failed (are Debian's package sources "
                           f"reachable? run apt-get update once): {r.stderr.strip()[-300:]}")
    x = workdir / "x"
    subprocess.run(["dpkg-deb", "-x", debs[0], str(x)], check=True, timeout=300)
    hits = glob.glob(str(x / "usr/lib/python3*/dist-packages" / MOVPAR))
    if not hits:
        raise RuntimeError(f"{debs[0]} has no {MOVPAR}")
    return Path(hits[0])


def convert(movpar: Path, out_dir: Path, peak_deg: float = PEAK_DEG) -> dict:
    a = np.loadtxt(movpar, ndmin=2)
    if a.ndim != 2 or a.shape[1] < 3 or a.shape[0] < 20 or not np.all(np.isfinite(a)):
        raise ValueError(f"{movpar}: expected at least 20 rows of >= 3 finite columns, got {a.shape}")
    r = a[:, :3]
    peak = float(np.degrees(np.linalg.norm(r, axis=1)).max())
    if peak <= 0:
        raise ValueError(f"{movpar}: the recording has no rotation")
    scale = peak_deg / peak
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path = out_dir / "mcflirt_peak30.csv"
    with open(csv_path, "w") as f:
        f.write("t,rx,ry,rz\n")
        for i, v in enumerate(r * scale):
            f.write(f"{i},{v[0]:.9g},{v[1]:.9g},{v[2]:.9g}\n")
    info = {"source": f"Debian python3-nipype {MOVPAR} (FSL MCFLIRT, real fMRI run)",
            "volumes": int(a.shape[0]), "recorded_peak_deg": peak, "scale": scale,
            "peak_deg": peak_deg, "file": csv_path.name}
    (out_dir / "mcflirt_peak30.json").write_text(json.dumps(info, indent=2) + "\n")
    return info


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="folder for the trajectory CSV")
    ap.add_argument("--movpar", default=None, help="an MCFLIRT .par file instead of nipype's")
    args = ap.parse_args(argv)
    try:
        if args.movpar:
            info = convert(Path(args.movpar), Path(args.out))
        elif _installed_movpar() is not None:
            info = convert(_installed_movpar(), Path(args.out))
        else:
            with tempfile.TemporaryDirectory(prefix="dpmt_nipype_") as d:
                info = convert(_downloaded_movpar(Path(d)), Path(args.out))
    except (OSError, ValueError, RuntimeError, subprocess.CalledProcessError) as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 1
    print(f"{PROG}: {info['volumes']} volumes, recorded peak rotation {info['recorded_peak_deg']:.3f} deg, "
          f"scaled x{info['scale']:.2f} to {info['peak_deg']:g} deg -> {Path(args.out) / info['file']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
