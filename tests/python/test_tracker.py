# SPDX-License-Identifier: Apache-2.0
"""The steering entry point (dpmt.Tracker over dpmt_tracker_*; include/dpmt/dpmt.h, "steering"):
the reference is the first slice not lost, next_plane is dpmt.prescribe of the planned plane by
the predicted motion when the gate lets it through and the planned plane otherwise, and misuse
is refused with clear errors."""
import copy
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "reference"))

import dpmt  # noqa: E402
from dpmt_ref import simulator as sim  # noqa: E402

MODEL = REPO / "models" / "dpmt-fetal64m" / "dpmt-fetal64m.dpmt"


@pytest.fixture(scope="module")
def model():
    return dpmt.Model(str(MODEL))


@pytest.fixture(scope="module")
def acquisition(phantom_volume):
    """Ten slices of a moving phantom on the planned coronal planes, with their masks."""
    seq = sim.simulate_sequence(phantom_volume, np.random.default_rng(5), size=64, n_est=10, n_pred=10,
                                centring="slice_mask")
    n, eu, ev = sim.plane_axes("coronal")
    c = phantom_volume.centre
    planned = [dpmt.SliceFrame(c + s * n, eu, np.cross(ev, eu), ev) for s in seq.offsets[:10]]
    slices = [sim.render_plane(phantom_volume, seq.rotations[t], planned[t].centre_mm, eu, ev, 2.0, 64)
              for t in range(10)]
    return planned, slices


def test_gate_zero_prescribes_what_the_session_and_geometry_calls_give(model, acquisition):
    """With gate 0 the tracker's plane is prescribe(planned, reference, prediction, centre), the
    reference, the prediction and the brain centre (the mask-area-weighted mean of the window's
    slice centres) computed by hand from a plain session."""
    planned, slices = acquisition
    window = 4  # shorter than the acquisition, so the mean drops old slices
    with dpmt.Tracker(model, window=window, gate_deg=0.0, persistence=1) as tracker, \
            model.session(window=window, horizon=1) as session:
        ref, centres, weights = None, [], []
        for t in range(10):
            img, mask = slices[t]
            if t >= 1:
                got = tracker.next_plane(planned[t])
                want = dpmt.prescribe(planned[t], ref[0], pred, brain)
                assert tracker.last_steered
                for k in ("centre_mm", "e_u", "e_n", "e_v"):
                    np.testing.assert_allclose(getattr(got, k), getattr(want, k), rtol=0, atol=1e-9)
            r = tracker.push(img, 2.0, mask=mask, frame=planned[t])
            s = session.push(img, 2.0, mask=mask)
            centre, _ = session.newest_canvas()
            world = dpmt.pose_to_world(planned[t], centre, s.estimate)
            np.testing.assert_array_equal(r.estimate, s.estimate)
            np.testing.assert_allclose(r.rotation_world, world[0], atol=1e-12)
            np.testing.assert_allclose(r.slice_centre_mm, world[1], atol=1e-9)
            centres, weights = (centres + [world[1]])[-window:], (weights + [mask.sum() * 2.0 * 2.0])[-window:]
            brain = np.average(np.array(centres), axis=0, weights=weights)
            np.testing.assert_allclose(r.brain_centre_mm, brain, atol=1e-9)
            if ref is None:
                ref = world
            assert r.reference_slice == 0 and r.slice_index == t and not r.lost
            pred = dpmt.pose_to_world(planned[t], centre, s.predictions[0])[0]
            session.advance()


def test_the_gate_keeps_the_planned_plane(model, acquisition):
    planned, slices = acquisition
    for gate in (-1.0, 180.0):
        with dpmt.Tracker(model, gate_deg=gate) as tracker:
            for t in range(4):
                if t:
                    plane = tracker.next_plane(planned[t])
                    assert not tracker.last_steered
                    np.testing.assert_array_equal(plane.centre_mm, planned[t].centre_mm)
                    np.testing.assert_array_equal(plane.e_n, planned[t].e_n)
                tracker.push(*slices[t][:1], 2.0, mask=slices[t][1], frame=planned[t])


def test_the_reference_is_the_first_slice_not_lost(model, acquisition):
    planned, slices = acquisition
    with dpmt.Tracker(model, gate_deg=0.0, persistence=1) as tracker:
        # before any slice, and after only lost ones, the planned plane comes back
        assert tracker.next_plane(planned[0]).centre_mm.tolist() == planned[0].centre_mm.tolist()
        r0 = tracker.push(None, 2.0, frame=planned[0])
        assert r0.lost and r0.reference_slice == -1 and r0.motion_deg == 0.0
        tracker.next_plane(planned[1])
        assert not tracker.last_steered
        r1 = tracker.push(slices[1][0], 2.0, mask=slices[1][1], frame=planned[1])
        assert not r1.lost and r1.reference_slice == 1 and r1.motion_deg == 0.0
        tracker.next_plane(planned[2])
        assert tracker.last_steered
        r2 = tracker.push(slices[2][0], 2.0, mask=slices[2][1], frame=planned[2])
        assert r2.reference_slice == 1 and r2.motion_deg > 0.0
        # a lost slice leaves the brain centre as it was and reports it as its own
        np.testing.assert_array_equal(r0.slice_centre_mm, r0.brain_centre_mm)
        np.testing.assert_array_equal(r0.brain_centre_mm, planned[0].centre_mm)  # nothing seen yet
        tracker.next_plane(planned[3])
        r3 = tracker.push(None, 2.0, frame=planned[3])
        assert r3.lost
        np.testing.assert_array_equal(r3.brain_centre_mm, r2.brain_centre_mm)
        np.testing.assert_array_equal(r3.slice_centre_mm, r2.brain_centre_mm)


def test_horizon_and_a_chosen_reference(model, acquisition):
    """horizon: the result carries the session's predictions; reference N: no reference (and no
    steering) before slice N, then slice N."""
    planned, slices = acquisition
    with dpmt.Tracker(model, gate_deg=0.0, persistence=1, horizon=3, reference=2) as tracker, \
            model.session(horizon=3) as session:
        for t in range(5):
            img, mask = slices[t]
            if t >= 1:
                plane = tracker.next_plane(planned[t])
                assert tracker.last_steered == (t >= 3)
                if t < 3:
                    np.testing.assert_array_equal(plane.e_n, planned[t].e_n)
            r = tracker.push(img, 2.0, mask=mask, frame=planned[t])
            s = session.push(img, 2.0, mask=mask)
            session.advance()
            assert r.predictions.shape == (3, 4)
            np.testing.assert_array_equal(r.predictions, s.predictions)
            np.testing.assert_array_equal(r.canvas_centre_mm, session.newest_canvas()[0])
            assert r.reference_slice == (2 if t >= 2 else -1)
    with pytest.raises(dpmt.InvalidArgument, match="reference"):
        dpmt.Tracker(model, reference=-5)
    with pytest.raises(dpmt.InvalidArgument, match="horizon"):
        dpmt.Tracker(model, horizon=-1)


def test_misuse_is_refused(model, acquisition):
    planned, slices = acquisition
    with pytest.raises(dpmt.InvalidArgument, match="gate_deg"):
        dpmt.Tracker(model, gate_deg=float("nan"))
    with pytest.raises(dpmt.InvalidArgument, match="gate_deg"):
        dpmt.Tracker(model, gate_deg=500.0)
    t = dpmt.Tracker(model)
    with pytest.raises(ValueError, match="frame"):
        t.push(slices[0][0], 2.0, mask=slices[0][1])
    with pytest.raises(dpmt.InvalidArgument, match="mask"):
        t.push(slices[0][0], 2.0, frame=planned[0])  # a slice_mask model needs the mask
    with pytest.raises(TypeError, match="copied"):
        copy.copy(t)
    bad = dpmt.SliceFrame(np.zeros(3), np.array([1.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0, 0, 1.0]))
    with pytest.raises(dpmt.BadInput):
        t.push(slices[0][0], 2.0, mask=slices[0][1], frame=bad)  # not an orthonormal frame
    r = t.push(slices[0][0], 2.0, mask=slices[0][1], frame=planned[0])
    assert r.slice_index == 0  # the refused pushes left no trace
    with pytest.raises(dpmt.StateError, match="session"):
        model.close()  # the tracker's session keeps the model
    import ctypes
    stale = ctypes.c_void_p(t._h.value)
    t.close()
    f = planned[1]._c()
    with pytest.raises(dpmt.StateError, match="not a live tracker"):
        dpmt._check(dpmt._lib.dpmt_tracker_push(stale, None, ctypes.byref(f), None))


def _part_way(a, b, w):
    """exp(w log(B A^T)) A of two angle-axis world rotations (the tracker's soft gate)."""
    from scipy.spatial.transform import Rotation as Rot
    A, B = Rot.from_rotvec(a), Rot.from_rotvec(b)
    return (Rot.from_rotvec(w * (B * A.inv()).as_rotvec()) * A).as_rotvec()


def _angle_deg(a, b):
    from scipy.spatial.transform import Rotation as Rot
    return float(np.degrees((Rot.from_rotvec(b) * Rot.from_rotvec(a).inv()).magnitude()))


@pytest.mark.parametrize("gate,ramp,anchors", [(2.0, 60.0, 2), (3.0, 0.0, 3), (1.0, 40.0, 1)])
def test_soft_gate_and_anchors_by_hand(model, acquisition, gate, ramp, anchors):
    """The gate's motion is the mean from the first `gate_anchors` slices (those older than the slice
    measured); a prediction that moved m steers min(1, (m - gate) / ramp) of the way: the plane is
    prescribe(planned, reference, part way from the reference to the prediction, centre), all
    recomputed here from a plain session and the geometry calls."""
    planned, slices = acquisition
    steered_any = partial = False
    with dpmt.Tracker(model, gate_deg=gate, persistence=1, ramp_deg=ramp, gate_anchors=anchors) as tracker, \
            model.session(horizon=1) as session:
        anchor_rot, beyond = [], 0
        for t in range(10):
            img, mask = slices[t]
            if t >= 1:
                got = tracker.next_plane(planned[t])
                moved = np.mean([_angle_deg(a, pred) for k, a in enumerate(anchor_rot) if k == 0 or k < t - 1])
                steer = beyond >= 1 and moved >= gate
                w = min(1.0, (moved - gate) / ramp) if steer and ramp > 0 else 1.0
                steer = steer and w > 0
                assert tracker.last_steered == steer, t
                want = dpmt.prescribe(planned[t], anchor_rot[0], _part_way(anchor_rot[0], pred, w), r.brain_centre_mm) \
                    if steer else planned[t]
                for k in ("centre_mm", "e_u", "e_n", "e_v"):
                    np.testing.assert_allclose(getattr(got, k), getattr(want, k), rtol=0, atol=1e-9)
                steered_any |= steer
                partial |= steer and w < 1
            r = tracker.push(img, 2.0, mask=mask, frame=planned[t])
            s = session.push(img, 2.0, mask=mask)
            centre, _ = session.newest_canvas()
            rot = dpmt.pose_to_world(planned[t], centre, s.estimate)[0]
            if len(anchor_rot) < anchors:
                anchor_rot.append(rot)
            gated = np.mean([_angle_deg(a, rot) for k, a in enumerate(anchor_rot) if k == 0 or k < t])
            beyond = beyond + 1 if gated >= gate else 0
            assert r.beyond_gate == beyond, t
            assert abs(r.gate_motion_deg - gated) < 1e-9, t
            pred = dpmt.pose_to_world(planned[t], centre, s.predictions[0])[0]
            session.advance()
    assert steered_any, "the case steers somewhere (else it would prove little)"
    assert partial == (ramp > 0), "the soft gate steered part of the way (and a hard one never does)"


def test_soft_gate_and_anchor_arguments_are_checked(model):
    for kw, word in (({"ramp_deg": -1.0}, "ramp_deg"), ({"ramp_deg": float("nan")}, "ramp_deg"),
                     ({"ramp_deg": 181.0}, "ramp_deg"), ({"gate_anchors": 0}, "gate_anchors"),
                     ({"gate_anchors": 9}, "gate_anchors")):
        with pytest.raises(dpmt.InvalidArgument, match=word):
            dpmt.Tracker(model, **kw)
    with dpmt.Tracker(model) as t:
        assert (t.ramp_deg, t.gate_anchors) == (dpmt.DEFAULT_RAMP_DEG, dpmt.DEFAULT_GATE_ANCHORS)
