# SPDX-License-Identifier: Apache-2.0
"""Scanner geometry in `dpmt track`, the C API and the Python binding (docs/DESIGN.md, "Poses,
frames and world coordinates"): the stack's affine gives the slice frame; in-plane flips and
swaps are undone before inference; world poses (F R, brain centre) follow the affine.

The acquisitions come from the simulator with their true geometry (dpmt_ref.simulate:
--storage, --scene-rotation, --fov-shift): the same acquisition stored in each of the eight
in-plane storages, the whole scene rotated obliquely (same voxels, affine G A), and the brain
off-centre in a 256 mm field of view. Consistency checks use the phantom volume (no atlas
needed); the accuracy check against the true world poses uses a held-out atlas week.
"""
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "reference"))
DPMT = REPO / "build" / "dpmt"
MODEL = REPO / "models" / "dpmt-fetal64m" / "dpmt-fetal64m.dpmt"
ATLAS_DIR = REPO.parent / "shared" / "data" / "crl-fetal-atlas"

pytestmark = pytest.mark.skipif(
    not DPMT.exists(), reason=f"dpmt binary not built at {DPMT} (cmake -S . -B build && cmake --build build)")

from dpmt_ref import simulate as simw  # noqa: E402
from dpmt_ref import simulator as sim  # noqa: E402
from dpmt_ref.geometry import euler_to_matrix, matrix_to_rotvec, rotvec_geodesic_deg, rotvec_to_matrix  # noqa: E402


def acquisition(volume, out, seed=3, **kw):
    rng = np.random.default_rng(seed)
    seq = sim.simulate_sequence(volume, rng, size=64, n_est=10, n_pred=10, centring="slice_mask")
    simw.write_acquisition(seq, out, volume=volume, pixel_mm=kw.pop("pixel_mm", 1.0), **kw)
    return out


def track(acq, out_csv, *extra, model=MODEL, check=True):
    r = subprocess.run([str(DPMT), "track", "--model", str(model), "--input", str(acq / "stack.nii.gz"),
                        "--mask", str(acq / "mask.nii.gz"), "--output", str(out_csv), "--quiet", *extra],
                       capture_output=True, text=True)
    if check:
        assert r.returncode == 0, r.stderr
    return r


def rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def floats(rs, cols):
    return np.array([[float(r[c]) if r[c] != "" else np.nan for c in cols] for r in rs])


MODEL_COLS = ["rx", "ry", "rz", "z"]
WROT = ["wrx", "wry", "wrz"]
WCEN = ["cx", "cy", "cz"]


@pytest.fixture(scope="module")
def canonical(phantom_volume, tmp_path_factory):
    d = tmp_path_factory.mktemp("canonical")
    acq = acquisition(phantom_volume, d / "acq")
    track(acq, d / "p.csv", "--summary", str(d / "s.json"))
    return acq, rows(d / "p.csv"), json.loads((d / "s.json").read_text())


@pytest.mark.parametrize("storage", simw.STORAGES[1:])
def test_every_in_plane_storage_gives_the_canonical_result(phantom_volume, canonical, tmp_path, storage):
    _, base, base_summary = canonical
    acq = acquisition(phantom_volume, tmp_path / "acq", storage=storage)
    img = nib.load(str(acq / "stack.nii.gz"))
    assert not np.allclose(img.affine, nib.load(str(canonical[0] / "stack.nii.gz")).affine)  # really stored otherwise
    track(acq, tmp_path / "p.csv", "--summary", str(tmp_path / "s.json"))
    got = rows(tmp_path / "p.csv")
    # the model's outputs bit for bit (the CSV text), the world columns to rounding
    assert [[r[c] for c in MODEL_COLS] for r in got] == [[r[c] for c in MODEL_COLS] for r in base]
    np.testing.assert_allclose(floats(got, WROT), floats(base, WROT), atol=1e-6)
    # (the affine is stored as float32: a flipped origin moves by float rounding, ~1e-5 mm)
    np.testing.assert_allclose(floats(got, WCEN), floats(base, WCEN), atol=1e-4, equal_nan=True)
    s = json.loads((tmp_path / "s.json").read_text())
    inp = s["frame"]["in_plane"]
    assert inp["swap_ij"] == storage.startswith("swap")
    assert s["frame"]["e_u"] == pytest.approx(base_summary["frame"]["e_u"], abs=1e-12)
    assert s["warnings"] == []


def test_a_rotated_scene_gives_rotated_world_poses(phantom_volume, canonical, tmp_path):
    _, base, _ = canonical
    G = euler_to_matrix(np.array([20.0, -15.0, 30.0]))
    acq = acquisition(phantom_volume, tmp_path / "acq", storage="swap_flip_i", scene_rotation=G)
    track(acq, tmp_path / "p.csv", "--summary", str(tmp_path / "s.json"))
    got = rows(tmp_path / "p.csv")
    assert [[r[c] for c in MODEL_COLS] for r in got] == [[r[c] for c in MODEL_COLS] for r in base]
    Rw = rotvec_to_matrix(floats(got, WROT))
    Rb = rotvec_to_matrix(floats(base, WROT))
    np.testing.assert_allclose(Rw, G[None] @ Rb, atol=1e-6)
    cb, cg = floats(base, WCEN), floats(got, WCEN)
    ok = ~np.isnan(cb[:, 0])
    np.testing.assert_allclose(cg[ok], cb[ok] @ G.T, atol=1e-4)
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["frame"]["e_n"] == pytest.approx(list(G @ np.array([0.0, 1.0, 0.0])), abs=1e-6)
    # 39.7 degrees from the coronal normal: reported with the number
    assert s["frame"]["normal_angle_deg"] == pytest.approx(np.degrees(np.arccos(G[1, 1])), abs=1e-6)
    assert any("degrees from the model's training slice normal" in w for w in s["warnings"])


def test_an_off_centre_brain_in_a_large_field_of_view(phantom_volume, canonical, tmp_path):
    _, base, _ = canonical
    acq = acquisition(phantom_volume, tmp_path / "acq", fov_mm=256.0, fov_shift_mm=(41.0, -37.0))
    assert nib.load(str(acq / "stack.nii.gz")).shape[:2] == (256, 256)
    track(acq, tmp_path / "p.csv")
    got = rows(tmp_path / "p.csv")
    # whole-pixel shifts: the mask-centred canvases are the same samples, so the same poses
    assert [[r[c] for c in MODEL_COLS] for r in got] == [[r[c] for c in MODEL_COLS] for r in base]
    np.testing.assert_allclose(floats(got, WCEN), floats(base, WCEN), atol=1e-4, equal_nan=True)


def test_world_centre_follows_the_canvas_centre_and_z(phantom_volume, canonical):
    """cx,cy,cz = the slice's canvas centre (its mask centroid) - z e_n, checked against
    the mask file and the affine with numpy."""
    acq, base, _ = canonical
    img, msk = nib.load(str(acq / "stack.nii.gz")), nib.load(str(acq / "mask.nii.gz"))
    m = np.asarray(msk.dataobj) > 0
    A = img.affine
    for r in base:
        if r["horizon"] != "0" or r["lost"] == "1":
            continue
        k = int(r["slice"])
        ij = np.argwhere(m[:, :, k]).mean(axis=0)
        canvas_centre = A[:3, :3] @ np.array([ij[0], ij[1], k]) + A[:3, 3]
        e_n = A[:3, 2] / np.linalg.norm(A[:3, 2])
        want = canvas_centre - float(r["z"]) * e_n
        np.testing.assert_allclose(floats([r], WCEN)[0], want, atol=1e-3)


def test_rows_beyond_the_last_acquisition_have_no_centre(canonical):
    _, base, _ = canonical
    for r in base:
        beyond = int(r["t"]) + int(r["horizon"]) >= 10
        assert (r["cx"] == "") == beyond and (r["target_slice"] == "") == beyond
        assert r["wrx"] != ""


def test_gap_and_order_warnings_give_the_numbers(phantom_volume, canonical, tmp_path):
    acq, _, _ = canonical
    track(acq, tmp_path / "p.csv", "--order", "interleaved", "--summary", str(tmp_path / "s.json"))
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["frame"]["acquisition_step_mm"] == pytest.approx(10.0)
    assert any("10 mm apart" in w and "trained with 5 mm" in w for w in s["warnings"]), s["warnings"]
    rng = np.random.default_rng(3)
    seq = sim.simulate_sequence(phantom_volume, rng, size=64, n_est=10, n_pred=0, gap=3.0, centring="slice_mask")
    a3 = tmp_path / "gap3"
    simw.write_acquisition(seq, a3, volume=phantom_volume, pixel_mm=2.0)
    track(a3, tmp_path / "q.csv", "--summary", str(tmp_path / "t.json"))
    s = json.loads((tmp_path / "t.json").read_text())
    assert s["frame"]["slice_spacing_mm"] == pytest.approx(3.0)
    assert any("3 mm apart" in w for w in s["warnings"]), s["warnings"]


# ------------------------------------------------------------------------------- bad input
def _rewrite(acq, out, affine=None, zooms=None, mask_affine=None):
    out.mkdir()
    for name, A in (("stack", affine), ("mask", mask_affine if mask_affine is not None else affine)):
        img = nib.load(str(acq / f"{name}.nii.gz"))
        hdr = img.header.copy()
        if A is not None:  # written into the header as it is (nibabel would repair a singular one)
            hdr["qform_code"] = 0
            hdr["sform_code"] = 1
            for r, row in enumerate("xyz"):
                hdr[f"srow_{row}"] = A[r]
        new = nib.Nifti1Image(np.asarray(img.dataobj), None, hdr)
        if zooms is not None and name == "stack":
            new.header.set_zooms(zooms)
        nib.save(new, str(out / f"{name}.nii.gz"))
    return out


@pytest.mark.parametrize("kind,message", [
    ("singular", "singular"),
    ("sheared", "not orthogonal"),
    ("pixdim", "contradicts itself"),
    ("mask", "different affines"),
])
def test_bad_geometry_is_a_clear_error(canonical, tmp_path, kind, message):
    acq, _, _ = canonical
    A = nib.load(str(acq / "stack.nii.gz")).affine.copy()
    if kind == "singular":
        B = A.copy()
        B[:3, 1] = 0.0
        d = _rewrite(acq, tmp_path / "a", affine=B)
    elif kind == "sheared":
        B = A.copy()
        B[:3, 1] += 0.05 * B[:3, 0]
        d = _rewrite(acq, tmp_path / "a", affine=B)
    elif kind == "pixdim":
        d = _rewrite(acq, tmp_path / "a", zooms=(1.5, 1.0, 5.0))
    else:
        B = A.copy()
        B[:3, 3] += 2.0
        d = _rewrite(acq, tmp_path / "a", mask_affine=B)
        # only the mask differs: rewrite the stack with the original affine
        img = nib.load(str(acq / "stack.nii.gz"))
        nib.save(img, str(d / "stack.nii.gz"))
    r = track(d, tmp_path / "p.csv", check=False)
    assert r.returncode == 1, r.stderr
    assert message in r.stderr and "Traceback" not in r.stderr and "\n" == r.stderr[-1]
    assert not (tmp_path / "p.csv").exists()


def test_a_header_without_orientation_is_a_warning(canonical, tmp_path):
    acq, base, _ = canonical
    d = tmp_path / "a"
    d.mkdir()
    for name in ("stack", "mask"):
        img = nib.load(str(acq / f"{name}.nii.gz"))
        new = nib.Nifti1Image(np.asarray(img.dataobj), None)
        new.header.set_zooms((1.0, 1.0, 5.0))
        new.set_sform(None, code=0)
        new.set_qform(None, code=0)
        nib.save(new, str(d / f"{name}.nii.gz"))
    track(d, tmp_path / "p.csv", "--summary", str(tmp_path / "s.json"))
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["frame"]["affine_source"] == "pixdim"
    assert any("no orientation" in w for w in s["warnings"])


# ------------------------------------------------------------------------------- C API via Python
def test_binding_layout_orient_and_world_match_the_cli(phantom_volume, tmp_path):
    import dpmt
    acq = acquisition(phantom_volume, tmp_path / "acq", storage="swap_flip_j")
    track(acq, tmp_path / "p.csv", "--horizon", "0")
    want = rows(tmp_path / "p.csv")
    model = dpmt.Model(MODEL)
    img, msk = nib.load(str(acq / "stack.nii.gz")), nib.load(str(acq / "mask.nii.gz"))
    data, mask = np.asarray(img.dataobj, np.float32), np.asarray(msk.dataobj)
    L = model.stack_layout(img.affine, img.shape)
    # stored (j, i) with the second axis reversed: canvas a runs along j, reversed; b along i
    assert (L.swap_ij, L.flip_a, L.flip_b) == (True, True, False)
    np.testing.assert_allclose(L.slice0.matrix.T @ L.slice0.matrix, np.eye(3), atol=1e-12)
    with model.session(horizon=0) as s:
        for k in range(data.shape[2]):
            r = s.push(L.orient(data[:, :, k]), L.spacing_mm, mask=L.orient(mask[:, :, k]))
            assert [f"{float(v):.9g}" for v in r.estimate] == [want[k][c] for c in MODEL_COLS]
            centre, lost = s.newest_canvas()
            rot, c = dpmt.pose_to_world(L.frame(k), centre, r.estimate)
            np.testing.assert_allclose(rot, floats([want[k]], WROT)[0], atol=1e-7)
            np.testing.assert_allclose(c, floats([want[k]], WCEN)[0], atol=1e-5)
            s.advance()


def test_binding_geometry_errors():
    import dpmt
    model = dpmt.Model(MODEL)
    with pytest.raises(dpmt.BadInput, match="not orthogonal"):
        model.stack_layout([[1, 0.2, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], (8, 8))
    with pytest.raises(dpmt.BadInput, match="not finite"):
        model.stack_layout([[np.nan, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], (8, 8))
    with pytest.raises(dpmt.BadInput, match="last row"):
        model.stack_layout([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]], (8, 8))
    L = model.stack_layout(np.eye(4), (8, 8))
    bad = dpmt.SliceFrame(L.slice0.centre_mm, L.slice0.e_u, -L.slice0.e_n, L.slice0.e_v)  # left-handed
    with pytest.raises(dpmt.BadInput, match="right-handed"):
        dpmt.pose_to_world(bad, (0, 0), (0, 0, 0, 64))
    with model.session(horizon=0) as s, pytest.raises(dpmt.StateError, match="no slice pushed"):
        s.newest_canvas()


@pytest.mark.skipif(not ATLAS_DIR.exists(), reason=f"fetal atlas not found at {ATLAS_DIR}")
def test_world_poses_track_the_true_world_poses(tmp_path):
    """The shipped model on a held-out week, scene rotated obliquely and stored swapped: the
    world rotation error is the model-frame error (about 8 degrees mean on held-out weeks), and
    the centre's offset along the normal is within a few mm."""
    vol = sim.atlas_volume(26)
    G = euler_to_matrix(np.array([10.0, 25.0, -20.0]))
    errs, normal_err = [], []
    for seed in range(4):
        acq = acquisition(vol, tmp_path / f"acq{seed}", seed=seed, storage="swap", scene_rotation=G)
        track(acq, tmp_path / f"p{seed}.csv", "--horizon", "0")
        got = rows(tmp_path / f"p{seed}.csv")
        truth = rows(acq / "truth_world.csv")
        est = floats(got, WROT)
        tr = floats(truth[:len(got)], WROT)
        errs.extend(rotvec_geodesic_deg(est, tr))
        e_n = G @ np.array([0.0, 1.0, 0.0])
        normal_err.extend((floats(got, WCEN) - floats(truth[:len(got)], WCEN)) @ e_n)
    print(f"world rotation error {np.mean(errs):.2f} deg (median {np.median(errs):.2f}); centre along the "
          f"normal {np.mean(np.abs(normal_err)):.2f} mm")
    assert np.mean(errs) < 20.0
    assert np.mean(np.abs(normal_err)) < 3.0


# ------------------------------------------------------------------------------- prescription
def test_prescription_columns_are_the_trackers_next_planes(canonical, tmp_path):
    """px..uz on an h = 1 row = the tracker's plane for the next acquisition. With --gate 0 it
    is the target slice's planned plane turned by D = W_pred W_ref^T about the tracker's brain
    centre: the mean of the window's slice centres (the h = 0 rows' cx..cz), weighted by their
    mask areas (checked with numpy from the CSV's own world columns, the mask and the affine);
    with --gate 180 it is the planned plane, unsteered. Rows h != 1 have no plane."""
    acq, base, summary = canonical
    img = nib.load(str(acq / "stack.nii.gz"))
    A, img_shape = img.affine, img.shape
    mask = np.asanyarray(nib.load(str(acq / "mask.nii.gz")).dataobj) > 0.5
    pixel_area = np.linalg.norm(A[:3, 0]) * np.linalg.norm(A[:3, 1])
    e_n = A[:3, 2] / np.linalg.norm(A[:3, 2])
    e_i = A[:3, 0] / np.linalg.norm(A[:3, 0])
    for gate in ("0", "180"):
        track(acq, tmp_path / f"g{gate}.csv", "--gate", gate, "--summary", str(tmp_path / f"g{gate}.json"))
        got, s = rows(tmp_path / f"g{gate}.csv"), json.loads((tmp_path / f"g{gate}.json").read_text())
        ref = s["prescription_reference"]
        assert ref["acquisition"] == 0 and s["steering"]["gate_deg"] == float(gate)
        Wr = rotvec_to_matrix(np.array(ref["rotation_world"]))
        own = {int(r["t"]): floats([r], WCEN)[0] for r in got if r["horizon"] == "0"}
        checked = 0
        for r in got:
            if r["horizon"] != "1" or r["target_slice"] == "":
                assert r["px"] == "" and r["ux"] == "" and r["steered"] == ""
                continue
            t, k = int(r["t"]), int(r["target_slice"])
            planned_centre = A[:3, :3] @ np.array([(img_shape[0] - 1) / 2, (img_shape[1] - 1) / 2, k]) + A[:3, 3]
            D = rotvec_to_matrix(floats([r], WROT)[0]) @ Wr.T if gate == "0" else np.eye(3)
            w = np.array([mask[:, :, int(q["slice"])].sum() * pixel_area for q in got
                          if q["horizon"] == "0" and int(q["t"]) <= t])
            c = np.average(np.array([own[u] for u in range(t + 1)]), axis=0, weights=w)
            np.testing.assert_allclose(floats([r], ["px", "py", "pz"])[0], c + D @ (planned_centre - c), atol=1e-3)
            np.testing.assert_allclose(floats([r], ["nx", "ny", "nz"])[0], D @ e_n, atol=1e-6)
            np.testing.assert_allclose(floats([r], ["ux", "uy", "uz"])[0], D @ e_i, atol=1e-6)
            assert r["steered"] == ("1" if gate == "0" else "0")
            checked += 1
        assert checked == 9  # the next acquisition after each of the first nine
        assert s["steering"]["steered_acquisitions"] == (9 if gate == "0" else 0)
    # the default gate: the model columns are those of the canonical run
    assert [[r[c] for c in MODEL_COLS] for r in got] == [[r[c] for c in MODEL_COLS] for r in base]


def test_reference_option(canonical, tmp_path):
    acq, _, _ = canonical
    track(acq, tmp_path / "p.csv", "--reference", "3", "--summary", str(tmp_path / "s.json"))
    got = rows(tmp_path / "p.csv")
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["prescription_reference"]["acquisition"] == 3
    assert all(r["px"] == "" for r in got if int(r["t"]) < 3)  # made before the reference existed
    assert all(r["px"] != "" for r in got if int(r["t"]) >= 3 and r["horizon"] == "1" and r["target_slice"] != "")
    r = track(acq, tmp_path / "q.csv", "--reference", "10", check=False)
    assert r.returncode == 2 and "--reference 10" in r.stderr


def test_prescribe_binding_matches_numpy_and_checks_arguments():
    import dpmt
    rng = np.random.default_rng(4)
    frame = dpmt.SliceFrame(np.array([3.0, -20.0, 7.0]), np.eye(3)[0], np.eye(3)[1], np.eye(3)[2])
    for _ in range(5):
        w0, w1 = rng.normal(size=3), rng.normal(size=3)
        w0 *= 2.5 / max(2.5, np.linalg.norm(w0))
        w1 *= 2.5 / max(2.5, np.linalg.norm(w1))
        c = rng.normal(size=3) * 10
        ex = dpmt.prescribe(frame, w0, w1, c)
        D = rotvec_to_matrix(w1) @ rotvec_to_matrix(w0).T
        np.testing.assert_allclose(ex.centre_mm, c + D @ (frame.centre_mm - c), atol=1e-9)
        np.testing.assert_allclose(ex.matrix, D @ frame.matrix, atol=1e-12)
        R, t = dpmt.slice_to_reference(w0, w1, c)  # the inverse motion about c
        np.testing.assert_allclose(R, D.T, atol=1e-12)
        np.testing.assert_allclose(t, c - D.T @ c, atol=1e-9)
    with pytest.raises(dpmt.BadInput, match="beyond pi"):
        dpmt.prescribe(frame, [4.0, 0, 0], [0, 0, 0], [0, 0, 0])
    with pytest.raises(dpmt.BadInput, match="non-finite"):
        dpmt.prescribe(frame, [0, 0, 0], [np.inf, 0, 0], [0, 0, 0])
    with pytest.raises(dpmt.BadInput, match="beyond pi"):
        dpmt.slice_to_reference([0, 0, 0], [0, 4.0, 0], [0, 0, 0])


def test_closed_loop_oracle_is_exact_and_the_modes_run(phantom_volume):
    """The closed-loop simulation (dpmt_ref.closed_loop): prescribing from the true poses
    images exactly the planned anatomical slices; the fixed plan does not (the anatomy moves)."""
    import dpmt
    from dpmt_ref import closed_loop
    model = dpmt.Model(MODEL)
    errs, motion = closed_loop.run_sequence(model, phantom_volume, np.random.default_rng(2), gates=(None, 0.0, -1.0),
                                            policy={"persistence": 1})
    assert errs["oracle"].shape == (9, 2) and np.abs(errs["oracle"]).max() < 1e-5  # (arccos near 1: ~1e-6 deg of rounding)
    assert errs["fixed"][:, 0].mean() > 1.0 and motion.mean() > 1.0
    for m in ("steered", "steered_gate0", closed_loop.OPEN_LOOP):
        assert errs[m].shape == (9, 2) and np.all(np.isfinite(errs[m]))
    # never steering is the fixed plan; gate 0 steers every slice after the reference
    np.testing.assert_array_equal(errs["steered_gate-1"], errs["fixed"])
    assert errs["steered_gate-1_fraction"].sum() == 0 and errs["steered_gate0_fraction"].all()


def test_render_plane_matches_the_fixed_acquisition(phantom_volume):
    """simulator.render_plane on a planned plane gives render_acquisition's slice."""
    rng = np.random.default_rng(1)
    seq = sim.simulate_sequence(phantom_volume, rng, size=64, n_est=3, n_pred=7)
    imgs, masks = sim.render_acquisition(phantom_volume, seq.rotations[:3], seq.offsets[:3], 2.0, 128.0)
    n, eu, ev = sim.plane_axes("coronal")
    for t in range(3):
        img, mask = sim.render_plane(phantom_volume, seq.rotations[t], phantom_volume.centre + seq.offsets[t] * n,
                                     eu, ev, 2.0, 64)
        np.testing.assert_allclose(img, imgs[t], atol=1e-4)
        assert (mask == masks[t]).mean() > 0.999


def test_track_stack_gives_what_dpmt_track_writes(canonical, tmp_path):
    """dpmt.track_stack (Python, file paths or nibabel images) against the CLI's CSV on the same
    stack: the estimates and predictions bit for bit (as the CSV prints them), the world
    rotations and the tracker's planes to rounding; a bad order and a missing mask refused."""
    import dpmt
    acq, base, _ = canonical
    model = dpmt.Model(str(MODEL))
    tr = dpmt.track_stack(model, acq / "stack.nii.gz", acq / "mask.nii.gz", horizon=10)
    est = {int(r["t"]): r for r in base if r["horizon"] == "0"}
    assert len(tr.order) == len(est) and tr.reference == 0 and not tr.lost.any()
    for t, r in est.items():
        assert [f"{v:.9g}" for v in tr.estimates[t]] == [r[c] for c in MODEL_COLS]
        np.testing.assert_allclose(tr.rotation_world[t], floats([r], WROT)[0], atol=1e-6)
    for r in base:
        t, h = int(r["t"]), int(r["horizon"])
        if h >= 1:
            assert [f"{v:.9g}" for v in tr.predictions[t, h - 1]] == [r[c] for c in MODEL_COLS]
        if h == 1 and r["px"] != "":
            np.testing.assert_allclose(tr.next_planes[t].centre_mm, floats([r], ["px", "py", "pz"])[0], atol=1e-4)
            np.testing.assert_allclose(tr.next_planes[t].e_n, floats([r], ["nx", "ny", "nz"])[0], atol=1e-6)
            assert bool(tr.steered[t]) == (r["steered"] == "1")
    images = dpmt.track_stack(model, nib.load(str(acq / "stack.nii.gz")), nib.load(str(acq / "mask.nii.gz")))
    np.testing.assert_array_equal(images.estimates, tr.estimates)
    with pytest.raises(ValueError, match="order must list distinct"):
        dpmt.track_stack(model, acq / "stack.nii.gz", acq / "mask.nii.gz", order=[0, 0, 1])
    with pytest.raises(ValueError, match="give mask="):
        dpmt.track_stack(model, acq / "stack.nii.gz")


@pytest.mark.skipif(not ATLAS_DIR.exists(), reason=f"fetal atlas not found at {ATLAS_DIR}")
def test_gate_sweep_runs_the_grid_and_chooses_within_the_margin(tmp_path):
    """dpmt_ref.gate_sweep: a never-steering gate costs nothing on either motion, an always-steering
    one differs from the fixed plan; the choice is the lowest synthetic error within the margins,
    and the held-out weeks are refused."""
    from dpmt_ref import gate_sweep
    traj = tmp_path / "slow.csv"
    t = np.arange(60)
    traj.write_text("t,rx,ry,rz\n" + "".join(f"{i},{0.02 * np.sin(i / 7):.6f},{0.01 * np.cos(i / 5):.6f},0\n" for i in t))
    rows = gate_sweep.sweep(str(MODEL), str(traj), weeks=(24,), per_week=1, grid=((1, (-1.0, 0.0)), (2, (0.0,))),
                            ramps=(0.0,), progress=False)
    assert [(r["anchors"], r["gate_deg"]) for r in rows] == [(1, -1.0), (1, 0.0), (2, 0.0)]
    never = rows[0]
    assert never["recorded_minus_fixed_deg"] == 0 and never["synthetic_x_fixed"] == 1.0
    assert rows[1]["synthetic_deg"] != never["synthetic_deg"]
    best = gate_sweep.choose(rows, margin_deg=1e9, position_mm=1e9)
    assert best["synthetic_x_fixed"] == min(r["synthetic_x_fixed"] for r in rows)
    strict = gate_sweep.choose(rows, margin_deg=0.0, position_mm=0.0)  # the never-steering row qualifies
    ok = [r for r in rows if r["recorded_minus_fixed_deg"] <= 0 and r["position_minus_fixed_mm"] <= 0]
    assert strict in ok and strict["synthetic_x_fixed"] == min(r["synthetic_x_fixed"] for r in ok)
    assert gate_sweep.main(["--model", str(MODEL), "--trajectory", str(traj), "--out", str(tmp_path / "o"),
                            "--weeks", "26"]) == 1
