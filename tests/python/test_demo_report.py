# SPDX-License-Identifier: Apache-2.0
"""The demo's report (reference/dpmt_ref/demo_report.py): errors against the truth, the lost
slice marked from dpmt track's summary, the held-out figures printed beside."""
import json

import numpy as np

from dpmt_ref import demo_report


def test_report_prints_errors_and_marks_lost(tmp_path, capsys):
    truth = np.zeros((20, 4))
    truth[:, 0] = np.linspace(0, 0.5, 20)
    truth[:, 3] = 40 + 5 * np.arange(20)
    with open(tmp_path / "truth.csv", "w") as f:
        f.write("t,rx,ry,rz,z\n")
        for t, p in enumerate(truth):
            f.write(f"{t},{p[0]},{p[1]},{p[2]},{p[3]}\n")
    with open(tmp_path / "poses.csv", "w") as f:
        f.write("t,slice,horizon,rx,ry,rz,z\n")
        for t in range(10):
            for h in range(11):
                p = truth[min(t + h, 19)] + [0.01, 0, 0, 0.5]   # 0.57 deg off in rx
                f.write(f"{t},{t},{h},{p[0]},{p[1]},{p[2]},{p[3]}\n")
    (tmp_path / "summary.json").write_text(json.dumps({"acquisition_order": list(range(10)),
                                                       "lost_slice_indices": [4]}))
    (tmp_path / "metrics.json").write_text(json.dumps({"n_sequences": 800, "est_deg": 9.5, "osp_deg": 11.0,
                                                       "msp_deg": 20.0, "zero_velocity_msp_deg": 30.0}))
    rc = demo_report.main(["--poses", str(tmp_path / "poses.csv"), "--truth", str(tmp_path / "truth.csv"),
                           "--plot", str(tmp_path / "demo.png"), "--summary", str(tmp_path / "summary.json"),
                           "--held-out", str(tmp_path / "metrics.json"), "--title", "test, seed 1"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "estimation 0.57 deg" in out and "held-out fetal atlas weeks (800 sequences" in out
    assert "estimation 9.50 deg" in out
    assert (tmp_path / "demo.png").stat().st_size > 0


def test_report_rejects_a_bad_file(tmp_path, capsys):
    (tmp_path / "poses.csv").write_text("a,b\n1,2\n")
    (tmp_path / "truth.csv").write_text("t,rx,ry,rz,z\n0,0,0,0,0\n")
    rc = demo_report.main(["--poses", str(tmp_path / "poses.csv"), "--truth", str(tmp_path / "truth.csv"),
                           "--plot", str(tmp_path / "x.png")])
    assert rc == 1 and "expected columns" in capsys.readouterr().err
