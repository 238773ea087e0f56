"""Trainer: config validation (held-out weeks refused), progress, resumable checkpoints."""
import json

import pytest
import torch

from conftest import ATLAS_DIR
from dpmt_ref import train

TINY = {"model": {"input_size": 32, "channels": [4, 4, 8, 8], "kernels": [7, 3, 3, 3],
                  "strides": [2, 1, 1, 1], "paddings": ["same", "valid", "same", "same"],
                  "pools": [False, True, True, True], "hidden": 8},
        "train": {"total_sequences": 32, "batch": 8, "log_every": 1, "val_every_sequences": 16,
                  "val_sequences": 4, "threads": 1, "weeks": [30], "val_weeks": [24]}}


def write(tmp_path, cfg):
    p = tmp_path / "cfg.json"
    p.write_text(json.dumps(cfg))
    return str(p)


@pytest.mark.parametrize("key,weeks", [("weeks", [29, 36]), ("val_weeks", [27])])
def test_held_out_weeks_are_refused(tmp_path, key, weeks):
    cfg = json.loads(json.dumps(TINY))
    cfg["train"][key] = weeks
    with pytest.raises(ValueError, match="held out"):
        train.load_config(write(tmp_path, cfg))


def test_unknown_keys_are_refused(tmp_path):
    cfg = json.loads(json.dumps(TINY))
    cfg["train"]["learning_rate"] = 1
    with pytest.raises(ValueError, match="unknown train keys"):
        train.load_config(write(tmp_path, cfg))


def test_curriculum_widens_to_the_protocol():
    t = dict(train.DEFAULTS)
    assert train.curriculum(t, 0.0) == (20.0, 4)
    assert train.curriculum(t, 1.0) == (60.0, 8)
    assert train.lr_at(t, 0) == pytest.approx(1e-3)
    assert train.lr_at(t, t["total_sequences"]) == pytest.approx(1e-5)
    # a restart runs a new cosine from restart_at to the (larger) total
    r = dict(t, restart_at=t["total_sequences"], total_sequences=2 * t["total_sequences"])
    assert train.lr_at(r, r["restart_at"]) == pytest.approx(1e-3)
    assert train.lr_at(r, r["total_sequences"]) == pytest.approx(1e-5)


@pytest.mark.skipif(not ATLAS_DIR.exists(), reason=f"fetal atlas not found at {ATLAS_DIR}")
def test_train_resumes_from_checkpoint(tmp_path, capsys):
    cfg = write(tmp_path, TINY)
    out = tmp_path / "run"
    train.run(cfg, str(out), max_minutes=0.0)  # stops at once, still checkpoints
    ck = torch.load(out / "checkpoint.pt")
    assert ck["state"]["seen"] == 0
    assert train.run(cfg, str(out), None) == 0
    ck = torch.load(out / "checkpoint.pt")
    assert ck["state"]["seen"] == 32
    assert ck["state"]["history"], "validation ran"
    printed = capsys.readouterr().out
    assert "resumed at 0 sequences" in printed and "validation" in printed
    # A finished run resumed again does nothing more.
    assert train.run(cfg, str(out), None) == 0
    assert torch.load(out / "checkpoint.pt")["state"]["seen"] == 32
