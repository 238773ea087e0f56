#!/usr/bin/python3
# SPDX-License-Identifier: Apache-2.0
"""dpmt weight converter: a PyTorch checkpoint of the reference model -> a .dpmt model file.

    dpmt_convert.py CHECKPOINT.pt -o MODEL.dpmt
    dpmt_convert.py --random-init paper -o paper.dpmt     # freshly initialised reference model

The checkpoint is the trainer's ({'config': {...}, 'model': state_dict}; when it also holds
'ema_model', the weight average of a run with ema_decay, those weights are converted) or a plain
state_dict with --config CONFIG.json. Every tensor's name and shape is checked against the
architecture; problems are listed in plain words and nothing is written. Self-test vectors
(random windows with one all-zero lost slice, outputs computed by PyTorch) are embedded so
that `dpmt verify` can check the engine against PyTorch on any machine.
"""
from __future__ import annotations

import argparse
import datetime
import hashlib
import importlib
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
sys.path.insert(0, os.path.join(REPO, "reference"))

import torch  # noqa: E402

from dpmt_ref.model import POSE_SIZE, DpmtNet, ModelConfig, randomize_for_test, small_config  # noqa: E402
from dpmt_ref.simulator import DEFAULT_GAP_MM, Z_OFFSET_MM  # noqa: E402

CONVERTER_VERSION = "1.0.0"
SCHEMA = os.path.join(REPO, "schema", "dpmt.fbs")


class ConversionError(Exception):
    pass


def load_schema_module():
    """Generates the FlatBuffers Python code from schema/dpmt.fbs (never committed)."""
    out = os.environ.get("DPMT_FBS_PY_DIR") or tempfile.mkdtemp(prefix="dpmt_fbs_")
    model_py = os.path.join(out, "dpmtfb", "Model.py")
    if not os.path.exists(model_py) or os.path.getmtime(model_py) < os.path.getmtime(SCHEMA):
        try:
            subprocess.run(["flatc", "--python", "-o", out, SCHEMA], check=True,
                           capture_output=True, text=True)
        except FileNotFoundError:
            raise ConversionError("flatc not found: install flatbuffers-compiler "
                                  "(scripts/install-deps.sh)")
        except subprocess.CalledProcessError as e:
            raise ConversionError(f"flatc failed on {SCHEMA}: {e.stderr.strip()}")
    if out not in sys.path:
        sys.path.insert(0, out)
    return importlib.import_module("dpmtfb")


def expected_shapes(cfg: ModelConfig) -> dict:
    shapes = {}
    for i, b in enumerate(cfg.blocks()):
        p = f"cnn.{i}."
        shapes[p + "conv.weight"] = (b.out_channels, b.in_channels, b.kernel, b.kernel)
        for n in ("conv.bias", "bn.weight", "bn.bias", "bn.running_mean", "bn.running_var",
                  "prelu.weight"):
            shapes[p + n] = (b.out_channels,)
    h, f = cfg.hidden, cfg.feature_size()
    for name, nin in (("encoder", f), ("decoder", POSE_SIZE)):
        shapes[f"{name}.weight_ih"] = (4 * h, nin)
        shapes[f"{name}.weight_hh"] = (4 * h, h)
        shapes[f"{name}.bias_ih"] = (4 * h,)
        shapes[f"{name}.bias_hh"] = (4 * h,)
    for heads in ("enc_heads", "dec_heads"):
        if cfg.head_variant == "split":
            for part, nout in (("rot_xy", 2), ("rot_z", 1)):
                shapes[f"{heads}.{part}_hidden.weight"] = (h, h)
                shapes[f"{heads}.{part}_hidden.bias"] = (h,)
                shapes[f"{heads}.{part}_out.weight"] = (nout, h)
                shapes[f"{heads}.{part}_out.bias"] = (nout,)
        else:
            shapes[f"{heads}.rot.weight"] = (3, h)
            shapes[f"{heads}.rot.bias"] = (3,)
        shapes[f"{heads}.pos_z.weight"] = (1, h)
        shapes[f"{heads}.pos_z.bias"] = (1,)
    return shapes


def check_state_dict(state: dict, cfg: ModelConfig) -> dict:
    """Returns name -> float32 numpy array, or raises ConversionError listing every problem."""
    want = expected_shapes(cfg)
    problems = []
    arrays = {}
    for name, shape in want.items():
        if name not in state:
            problems.append(f"missing tensor '{name}' (expected shape {list(shape)})")
            continue
        t = state[name]
        got = tuple(t.shape)
        if got != shape:
            problems.append(f"tensor '{name}' has shape {list(got)}, the architecture needs "
                            f"{list(shape)}")
            continue
        a = t.detach().cpu().to(torch.float32).numpy()
        if not np.all(np.isfinite(a)):
            problems.append(f"tensor '{name}' contains NaN or infinite values")
            continue
        if name.endswith("running_var") and np.any(a < 0):
            problems.append(f"tensor '{name}' has negative variances")
            continue
        arrays[name] = np.ascontiguousarray(a)
    extra = [k for k in state if k not in want and not k.endswith("num_batches_tracked")]
    for k in extra:
        problems.append(f"unexpected tensor '{k}' (shape {list(state[k].shape)}) is not part "
                        f"of this architecture")
    if problems:
        raise ConversionError("the checkpoint does not match the architecture:\n  - "
                              + "\n  - ".join(problems))
    return arrays


def make_self_tests(net: DpmtNet, seed: int, cases, tolerance: float):
    """Random windows (whitened-like values) with one all-zero lost slice each."""
    rng = np.random.default_rng(seed)
    s = net.config.input_size
    tests = []
    for n, m in cases:
        x = rng.standard_normal((n, s, s)).astype(np.float32)
        lost = int(rng.integers(0, n))
        x[lost] = 0.0
        with torch.no_grad():
            est, pred = net(torch.from_numpy(x)[None], horizon=m)
        tests.append(dict(window=n, horizon=m, slices=x, lost=[lost],
                          estimates=est[0].numpy().astype(np.float32),
                          predictions=pred[0].numpy().astype(np.float32),
                          tolerance=tolerance))
    return tests


def _aligned_bytes(builder, data: bytes, alignment: int = 64) -> int:
    builder.StartVector(1, len(data), alignment)
    builder.head = builder.head - len(data)
    builder.Bytes[builder.head:builder.head + len(data)] = data
    return builder.EndVector()


def read_correction(path: str) -> dict:
    """An output correction written by ``dpmt_ref.correction`` (JSON: window, horizon, estimates,
    predictions, fit), checked."""
    try:
        with open(path) as f:
            c = json.load(f)
        window, horizon = int(c["window"]), int(c["horizon"])
        parts = {k: np.asarray(c[k], np.float32) for k in ("estimates", "predictions")}
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ConversionError(f"{path}: not an output correction ({e})")
    if not (1 <= window <= 64 and 1 <= horizon <= 64):
        raise ConversionError(f"{path}: window {window} and horizon {horizon} must be in [1, 64]")
    from dpmt_ref.correction import sizes
    for (key, a), want in zip(parts.items(), sizes(window, horizon)):
        if a.ndim != 1 or a.size != want:
            raise ConversionError(f"{path}: {a.size} {key} coefficients, window {window} and horizon {horizon} "
                                  f"need {want}")
        if not np.all(np.abs(a) <= 1000.0):
            raise ConversionError(f"{path}: {key} coefficients must be finite and within +-1000")
    return {"window": window, "horizon": horizon, **parts, "fit": json.dumps(c.get("fit", {}), sort_keys=True)}


def build_file(cfg: ModelConfig, arrays: dict, provenance: dict, tests, correction: dict | None = None) -> bytes:
    import flatbuffers
    load_schema_module()
    from dpmtfb import (Architecture, Centring, ConvBlock, DType, GateActivation, HeadVariant, SchemaVersion,
                         SliceNormal, Lstm, Model, Provenance, SelfTest, Tensor)

    total = sum(a.nbytes for a in arrays.values()) + sum(t["slices"].nbytes for t in tests)
    b = flatbuffers.Builder(total + (1 << 20))

    def fvec(arr):
        return b.CreateNumpyVector(np.ascontiguousarray(arr, dtype=np.float32).reshape(-1))

    tensor_offsets = []
    for name in sorted(arrays):  # sorted: the engine looks tensors up by binary search
        a = arrays[name]
        data = _aligned_bytes(b, a.astype("<f4").tobytes())
        shape = b.CreateNumpyVector(np.array(a.shape, dtype=np.int64))
        nm = b.CreateString(name)
        Tensor.Start(b)
        Tensor.AddName(b, nm)
        Tensor.AddShape(b, shape)
        Tensor.AddDtype(b, DType.DType.float32)
        Tensor.AddData(b, data)
        tensor_offsets.append(Tensor.End(b))
    Model.StartTensorsVector(b, len(tensor_offsets))
    for off in reversed(tensor_offsets):
        b.PrependUOffsetTRelative(off)
    tensors_vec = b.EndVector()

    test_offsets = []
    for t in tests:
        sl, est, pr = fvec(t["slices"]), fvec(t["estimates"]), fvec(t["predictions"])
        lost = b.CreateNumpyVector(np.array(t["lost"], dtype=np.int32))
        SelfTest.Start(b)
        SelfTest.AddWindow(b, t["window"])
        SelfTest.AddHorizon(b, t["horizon"])
        SelfTest.AddSlices(b, sl)
        SelfTest.AddLostSlices(b, lost)
        SelfTest.AddEstimates(b, est)
        SelfTest.AddPredictions(b, pr)
        SelfTest.AddTolerance(b, t["tolerance"])
        test_offsets.append(SelfTest.End(b))
    Model.StartSelfTestsVector(b, len(test_offsets))
    for off in reversed(test_offsets):
        b.PrependUOffsetTRelative(off)
    tests_vec = b.EndVector()

    block_offsets = []
    for spec in cfg.blocks():
        ConvBlock.Start(b)
        ConvBlock.AddKernel(b, spec.kernel)
        ConvBlock.AddStride(b, spec.stride)
        ConvBlock.AddPadTop(b, spec.pad[0])
        ConvBlock.AddPadBottom(b, spec.pad[1])
        ConvBlock.AddPadLeft(b, spec.pad[2])
        ConvBlock.AddPadRight(b, spec.pad[3])
        ConvBlock.AddInChannels(b, spec.in_channels)
        ConvBlock.AddOutChannels(b, spec.out_channels)
        ConvBlock.AddPool(b, spec.pool)
        ConvBlock.AddBnEpsilon(b, cfg.bn_epsilon)
        block_offsets.append(ConvBlock.End(b))
    Architecture.StartBlocksVector(b, len(block_offsets))
    for off in reversed(block_offsets):
        b.PrependUOffsetTRelative(off)
    blocks_vec = b.EndVector()

    gate = (GateActivation.GateActivation.hard_sigmoid if cfg.gate_activation == "hard_sigmoid"
            else GateActivation.GateActivation.sigmoid)

    def lstm(nin):
        Lstm.Start(b)
        Lstm.AddInputSize(b, nin)
        Lstm.AddHiddenSize(b, cfg.hidden)
        Lstm.AddGateActivation(b, gate)
        return Lstm.End(b)

    enc, dec = lstm(cfg.feature_size()), lstm(POSE_SIZE)
    Architecture.Start(b)
    Architecture.AddInputSize(b, cfg.input_size)
    Architecture.AddFieldOfViewMm(b, 128.0)
    Architecture.AddBlocks(b, blocks_vec)
    Architecture.AddFeatureSize(b, cfg.feature_size())
    Architecture.AddEncoder(b, enc)
    Architecture.AddDecoder(b, dec)
    Architecture.AddHeadVariant(b, HeadVariant.HeadVariant.split if cfg.head_variant == "split"
                                else HeadVariant.HeadVariant.single)
    Architecture.AddPoseSize(b, POSE_SIZE)
    Architecture.AddTrainingWindow(b, cfg.training_window)
    Architecture.AddDecoderResidual(b, bool(cfg.decoder_residual))
    Architecture.AddCentring(b, Centring.Centring.slice_mask if cfg.centring == "slice_mask"
                             else Centring.Centring.brain_centre)
    # dpmt_ref.train trains on the simulator's coronal slices DEFAULT_GAP_MM apart (equal to
    # the schema's defaults, so FlatBuffers stores nothing for them: the bytes do not change)
    Architecture.AddTrainingSliceNormal(b, SliceNormal.SliceNormal.coronal)
    Architecture.AddTrainingGapMm(b, float(DEFAULT_GAP_MM))
    Architecture.AddZOffsetMm(b, float(Z_OFFSET_MM))  # the simulator's training targets: z = offset + this
    arch = Architecture.End(b)

    strs = {k: b.CreateString(str(v)) for k, v in provenance.items()}
    Provenance.Start(b)
    Provenance.AddConverterVersion(b, strs["converter_version"])
    Provenance.AddSourceFile(b, strs["source_file"])
    Provenance.AddSourceSha256(b, strs["source_sha256"])
    Provenance.AddTrainingConfig(b, strs["training_config"])
    Provenance.AddCreatedUtc(b, strs["created_utc"])
    Provenance.AddNotes(b, strs["notes"])
    prov = Provenance.End(b)

    corr = None
    if correction is not None:
        from dpmtfb import Correction
        est_vec, pred_vec = fvec(correction["estimates"]), fvec(correction["predictions"])
        fit = b.CreateString(correction["fit"])
        Correction.Start(b)
        Correction.AddWindow(b, correction["window"])
        Correction.AddHorizon(b, correction["horizon"])
        Correction.AddEstimates(b, est_vec)
        Correction.AddPredictions(b, pred_vec)
        Correction.AddFit(b, fit)
        corr = Correction.End(b)

    Model.Start(b)
    Model.AddSchemaVersion(b, SchemaVersion.SchemaVersion.current)  # the schema's own number
    Model.AddArchitecture(b, arch)
    Model.AddTensors(b, tensors_vec)
    Model.AddProvenance(b, prov)
    Model.AddSelfTests(b, tests_vec)
    if corr is not None:
        Model.AddCorrection(b, corr)
    root = Model.End(b)
    b.FinishSizePrefixed(root, file_identifier=b"DPMT")
    return bytes(b.Output())


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_checkpoint(path: str, config_path: str | None):
    try:
        ckpt = torch.load(path, map_location="cpu")
    except Exception as e:  # torch raises many kinds for a bad file
        raise ConversionError(f"{path}: cannot be read as a PyTorch checkpoint ({e})")
    cfg_dict = None
    if config_path:
        with open(config_path) as f:
            cfg_dict = json.load(f)
        cfg_dict = cfg_dict.get("model", cfg_dict)
    training = {}
    if isinstance(ckpt, dict) and "config" in ckpt and ("model" in ckpt or "state_dict" in ckpt):
        state = ckpt.get("model", ckpt.get("state_dict"))
        if ckpt.get("ema_model") is not None:  # the trainer's weight average (ema_decay): what ships
            state = ckpt["ema_model"]
        if cfg_dict is None:
            cfg_dict = ckpt["config"] if not isinstance(ckpt["config"], str) else json.loads(ckpt["config"])
        training = ckpt.get("training_config", {})
    elif isinstance(ckpt, dict) and all(hasattr(v, "shape") for v in ckpt.values()):
        state = ckpt
    else:
        raise ConversionError(f"{path}: neither a dpmt checkpoint nor a state_dict")
    if cfg_dict is None:
        raise ConversionError(f"{path} is a plain state_dict: give the architecture with "
                              f"--config CONFIG.json")
    try:
        cfg = ModelConfig.from_dict(cfg_dict)
    except (TypeError, ValueError) as e:
        raise ConversionError(f"bad model configuration: {e}")
    return cfg, state, training


def convert(checkpoint: str, output: str, config_path: str | None = None, seed: int = 1234,
            tolerance: float = 1e-4, notes: str = "", correction_path: str | None = None) -> dict:
    cfg, state, training = read_checkpoint(checkpoint, config_path)
    correction = read_correction(correction_path) if correction_path else None
    arrays = check_state_dict(state, cfg)
    net = DpmtNet(cfg)
    net.load_state_dict({k: torch.from_numpy(v) for k, v in arrays.items()}, strict=False)
    net.eval()
    w = cfg.training_window
    tests = make_self_tests(net, seed, [(w, 10), (max(1, w // 2), 15), (1, 1)], tolerance)
    prov = dict(converter_version=CONVERTER_VERSION,
                source_file=os.path.basename(checkpoint),
                source_sha256=sha256_file(checkpoint),
                training_config=json.dumps({"model": cfg.to_dict(), "training": training},
                                           sort_keys=True),
                created_utc=datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
                notes=notes)
    data = build_file(cfg, arrays, prov, tests, correction)
    tmp = output + ".tmp"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, output)
    return dict(bytes=len(data), tensors=len(arrays),
                parameters=int(sum(a.size for a in arrays.values())), config=cfg)


def random_checkpoint(kind: str, seed: int, path: str) -> None:
    if kind == "paper":
        cfg = ModelConfig.paper()
    elif kind == "small":
        cfg = small_config()
    else:
        with open(kind) as f:
            cfg = ModelConfig.from_dict(json.load(f))
    torch.manual_seed(seed)
    net = randomize_for_test(DpmtNet(cfg), seed)
    torch.save({"config": cfg.to_dict(), "model": net.state_dict(),
                "training_config": {"note": f"freshly initialised ({kind}, seed {seed}), untrained"}},
               path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", nargs="?", help="PyTorch checkpoint or state_dict (.pt)")
    ap.add_argument("-o", "--output", required=True, help="output .dpmt file")
    ap.add_argument("--config", help="model configuration JSON (for a plain state_dict)")
    ap.add_argument("--random-init", metavar="paper|small|CONFIG.json",
                    help="convert a freshly initialised reference model instead of a checkpoint "
                         "(random weights with non-trivial batch-norm statistics)")
    ap.add_argument("--seed", type=int, default=1234, help="seed for random init and self-tests")
    ap.add_argument("--tolerance", type=float, default=1e-4, help="self-test tolerance")
    ap.add_argument("--notes", default="", help="free text stored in the provenance")
    ap.add_argument("--correction", metavar="JSON", default=None,
                    help="store this output correction (written by python3 -m dpmt_ref.correction) "
                         "in the model file")
    args = ap.parse_args(argv)
    torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    try:
        if args.random_init:
            if args.checkpoint:
                raise ConversionError("give either a checkpoint or --random-init, not both")
            with tempfile.TemporaryDirectory() as d:
                ck = os.path.join(d, f"random_{os.path.basename(args.random_init)}.pt")
                random_checkpoint(args.random_init, args.seed, ck)
                info = convert(ck, args.output, None, args.seed, args.tolerance, args.notes,
                               args.correction)
        elif args.checkpoint:
            info = convert(args.checkpoint, args.output, args.config, args.seed, args.tolerance,
                           args.notes, args.correction)
        else:
            raise ConversionError("no checkpoint given (or use --random-init paper|small)")
    except (ConversionError, OSError) as e:
        print(f"dpmt_convert: error: {e}", file=sys.stderr)
        return 1
    print(f"wrote {args.output}: {info['tensors']} tensors, {info['parameters']:,} parameters, "
          f"{info['bytes']:,} bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
