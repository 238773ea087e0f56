# SPDX-License-Identifier: Apache-2.0
"""PyTorch reference of the dpmt network (docs/DESIGN.md section 1).

Spatial encoder (conv -> batch norm -> PReLU -> optional 2x2 max pool per block), a temporal
LSTM encoder over the slices of a window, estimation heads on every encoder output, and an
LSTM decoder that runs free for a run-time horizon with its own heads.

The parameter names of this module are the tensor names of the .dpmt model file
(schema/dpmt.fbs), so the converter copies them one to one.
"""
from __future__ import annotations

import dataclasses
import json
import math
from typing import List, Optional, Sequence, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F

POSE_SIZE = 4


@dataclasses.dataclass
class BlockSpec:
    kernel: int
    stride: int
    pad: Tuple[int, int, int, int]  # top, bottom, left, right
    in_channels: int
    out_channels: int
    pool: bool
    in_size: int
    out_size: int  # after the optional pool


@dataclasses.dataclass
class ModelConfig:
    """Hyper-parameters of one network. `paper()` is the published configuration."""

    input_size: int = 128
    channels: Sequence[int] = (32, 32, 64, 128, 256, 512)
    kernels: Sequence[int] = (7, 3, 3, 3, 3, 3)
    strides: Sequence[int] = (2, 1, 1, 1, 1, 1)
    paddings: Sequence[str] = ("same", "valid", "same", "same", "same", "same")
    pools: Sequence[bool] = (False, True, True, True, True, True)
    hidden: int = 512
    gate_activation: str = "sigmoid"  # or "hard_sigmoid" (old Keras default)
    head_variant: str = "split"  # or "single"
    padding_style: str = "keras"  # "keras": same pads extra after; "torch": symmetric
    bn_epsilon: float = 1e-3
    training_window: int = 10
    # Decoder output convention: False = absolute poses from the decoder heads (the paper);
    # True = increments, each prediction = the decoder's input (the previous pose) + its
    # heads' output, whose z has no ReLU (an increment can be negative).
    decoder_residual: bool = False
    # Canvas convention the model is trained for (simulator.CENTRINGS): "brain_centre" or
    # "slice_mask" (each slice centred on its own brain-mask centroid, zero outside the mask).
    centring: str = "brain_centre"

    @staticmethod
    def paper() -> "ModelConfig":
        return ModelConfig()

    @staticmethod
    def from_dict(d: dict) -> "ModelConfig":
        known = {f.name for f in dataclasses.fields(ModelConfig)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown model config keys: {sorted(unknown)}")
        cfg = ModelConfig(**d)
        cfg.validate()
        return cfg

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    def validate(self) -> None:
        n = len(self.channels)
        for name in ("kernels", "strides", "paddings", "pools"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"config: {name} has {len(getattr(self, name))} entries, "
                                 f"channels has {n}")
        if self.gate_activation not in ("sigmoid", "hard_sigmoid"):
            raise ValueError(f"config: gate_activation must be sigmoid or hard_sigmoid, "
                             f"not {self.gate_activation!r}")
        if self.head_variant not in ("split", "single"):
            raise ValueError(f"config: head_variant must be split or single, "
                             f"not {self.head_variant!r}")
        if self.centring not in ("brain_centre", "slice_mask"):
            raise ValueError(f"config: centring must be brain_centre or slice_mask, "
                             f"not {self.centring!r}")
        if self.padding_style not in ("keras", "torch"):
            raise ValueError(f"config: padding_style must be keras or torch")
        self.blocks()  # raises when the spatial size collapses

    def blocks(self) -> List[BlockSpec]:
        out: List[BlockSpec] = []
        size, cin = self.input_size, 1
        for i, (c, k, s, p, pool) in enumerate(zip(self.channels, self.kernels, self.strides,
                                                   self.paddings, self.pools)):
            if p == "same":
                conv_out = -(-size // s)
                total = max((conv_out - 1) * s + k - size, 0)
                if self.padding_style == "keras":
                    before = total // 2
                    pad = (before, total - before, before, total - before)
                else:
                    sym = (k - 1) // 2
                    pad = (sym, sym, sym, sym)
            elif p == "valid":
                pad = (0, 0, 0, 0)
            else:
                raise ValueError(f"config: block {i} padding must be same or valid, not {p!r}")
            conv_out = (size + pad[0] + pad[1] - k) // s + 1
            after = conv_out // 2 if pool else conv_out
            if after < 1:
                raise ValueError(f"config: block {i} output is empty for input size "
                                 f"{self.input_size}; use fewer blocks or larger slices")
            out.append(BlockSpec(k, s, pad, cin, c, bool(pool), size, after))
            size, cin = after, c
        return out

    def feature_size(self) -> int:
        b = self.blocks()[-1]
        return b.out_channels * b.out_size * b.out_size


def small_config(**overrides) -> ModelConfig:
    """A fast configuration from the same hyper-parameters, for tests and CPU training."""
    d = dict(input_size=64, channels=(8, 8, 16, 16, 32), kernels=(7, 3, 3, 3, 3),
             strides=(2, 1, 1, 1, 1), paddings=("same", "valid", "same", "same", "same"),
             pools=(False, True, True, True, True), hidden=32)
    d.update(overrides)
    return ModelConfig.from_dict(d)


def gate_sigmoid(x: torch.Tensor, kind: str) -> torch.Tensor:
    if kind == "hard_sigmoid":  # Keras 2 definition
        return torch.clamp(0.2 * x + 0.5, 0.0, 1.0)
    return torch.sigmoid(x)


class ConvBlock(nn.Module):
    def __init__(self, spec: BlockSpec, eps: float):
        super().__init__()
        self.spec = spec
        self.conv = nn.Conv2d(spec.in_channels, spec.out_channels, spec.kernel, spec.stride)
        self.bn = nn.BatchNorm2d(spec.out_channels, eps=eps)
        self.prelu = nn.PReLU(spec.out_channels, init=0.25)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        t, b, l, r = self.spec.pad
        if t or b or l or r:
            x = F.pad(x, (l, r, t, b))
        x = self.prelu(self.bn(self.conv(x)))
        if self.spec.pool:
            x = F.max_pool2d(x, 2, 2)
        return x


class Lstm(nn.Module):
    """Single-layer LSTM with PyTorch's parameter layout and a selectable gate activation."""

    def __init__(self, input_size: int, hidden: int, gate_activation: str):
        super().__init__()
        self.hidden = hidden
        self.gate_activation = gate_activation
        self.weight_ih = nn.Parameter(torch.empty(4 * hidden, input_size))
        self.weight_hh = nn.Parameter(torch.empty(4 * hidden, hidden))
        self.bias_ih = nn.Parameter(torch.empty(4 * hidden))
        self.bias_hh = nn.Parameter(torch.empty(4 * hidden))
        bound = 1.0 / math.sqrt(hidden)
        for p in self.parameters():
            nn.init.uniform_(p, -bound, bound)

    def step(self, x_proj: torch.Tensor, h: torch.Tensor, c: torch.Tensor):
        """One step given the cached input projection W_ih x + b_ih + b_hh."""
        gates = x_proj + h @ self.weight_hh.t()
        i, f, g, o = gates.chunk(4, dim=-1)
        i = gate_sigmoid(i, self.gate_activation)
        f = gate_sigmoid(f, self.gate_activation)
        o = gate_sigmoid(o, self.gate_activation)
        g = torch.tanh(g)
        c = f * c + i * g
        h = o * torch.tanh(c)
        return h, c

    def project(self, x: torch.Tensor) -> torch.Tensor:
        return x @ self.weight_ih.t() + self.bias_ih + self.bias_hh


class Heads(nn.Module):
    """P block: pose [rx, ry, rz, z] from a hidden state."""

    def __init__(self, hidden: int, variant: str, z_relu: bool = True):
        super().__init__()
        self.variant = variant
        self.z_relu = z_relu
        if variant == "split":
            self.rot_xy_hidden = nn.Linear(hidden, hidden)
            self.rot_xy_out = nn.Linear(hidden, 2)
            self.rot_z_hidden = nn.Linear(hidden, hidden)
            self.rot_z_out = nn.Linear(hidden, 1)
        else:
            self.rot = nn.Linear(hidden, 3)
        self.pos_z = nn.Linear(hidden, 1)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        if self.variant == "split":
            rxy = math.pi * torch.tanh(self.rot_xy_out(torch.tanh(self.rot_xy_hidden(h))))
            rz = math.pi * torch.tanh(self.rot_z_out(torch.tanh(self.rot_z_hidden(h))))
            rot = torch.cat([rxy, rz], dim=-1)
        else:
            rot = math.pi * torch.tanh(self.rot(h))
        z = self.pos_z(h)
        if self.z_relu:
            z = torch.relu(z)
        return torch.cat([rot, z], dim=-1)


class DpmtNet(nn.Module):
    def __init__(self, config: Optional[ModelConfig] = None):
        super().__init__()
        self.config = config or ModelConfig.paper()
        self.config.validate()
        cfg = self.config
        self.cnn = nn.ModuleList(ConvBlock(b, cfg.bn_epsilon) for b in cfg.blocks())
        h = cfg.hidden
        self.encoder = Lstm(cfg.feature_size(), h, cfg.gate_activation)
        self.decoder = Lstm(POSE_SIZE, h, cfg.gate_activation)
        self.enc_heads = Heads(h, cfg.head_variant)
        self.dec_heads = Heads(h, cfg.head_variant, z_relu=not cfg.decoder_residual)

    def encode_slices(self, slices: torch.Tensor) -> torch.Tensor:
        """(B, n, S, S) -> features (B, n, F)."""
        b, n, s, _ = slices.shape
        x = slices.reshape(b * n, 1, s, s)
        for block in self.cnn:
            x = block(x)
        return x.reshape(b, n, -1)

    def _encode(self, window: torch.Tensor):
        """The spatial and temporal encoders over a window: features (B, n, F), the encoder
        states after each slice (B, n, H) twice (h, c), and the estimates (B, n, 4)."""
        if window.dim() == 3:
            window = window.unsqueeze(0)
        feats = self.encode_slices(window)
        b, n, _ = feats.shape
        proj = self.encoder.project(feats)
        h = feats.new_zeros(b, self.config.hidden)
        c = feats.new_zeros(b, self.config.hidden)
        hs, cs = [], []
        for t in range(n):
            h, c = self.encoder.step(proj[:, t], h, c)
            hs.append(h)
            cs.append(c)
        hs_t, cs_t = torch.stack(hs, dim=1), torch.stack(cs, dim=1)
        return feats, hs_t, cs_t, self.enc_heads(hs_t)

    def _decode(self, h, c, y, horizon: int, teacher: Optional[torch.Tensor] = None) -> torch.Tensor:
        """The free-running decoder from state (h, c) and first input y (..., 4): (..., horizon, 4).
        Each later input is its own previous prediction (teacher, if given, replaces them; used only
        for ablations); with ``decoder_residual`` each prediction is its input plus the heads' output."""
        preds = []
        for k in range(horizon):
            x = teacher[:, k] if (teacher is not None and k > 0) else y
            h, c = self.decoder.step(self.decoder.project(x), h, c)
            y = self.dec_heads(h)
            if self.config.decoder_residual:
                y = x + y
            preds.append(y)
        return torch.stack(preds, dim=-2) if preds else y.new_zeros(*y.shape[:-1], 0, POSE_SIZE)

    def forward_prefixes(self, window: torch.Tensor, horizon: int = 10, return_features: bool = False):
        """Predictions from every prefix of the window, as a streaming session makes them.

        window (B, n, S, S) -> estimates (B, n, 4), predictions (B, n, horizon, 4): row t is what
        the decoder predicts for slices t + 1 .. t + horizon after seeing slices 0 .. t (the
        encoder state after slice t, the decoder's first input estimate t). Row n - 1 equals
        ``forward``'s predictions. The n decoder runs are batched (they are cheap beside the CNN).
        """
        feats, hs, cs, est = self._encode(window)
        b, n, hid = hs.shape
        pred = self._decode(hs.reshape(b * n, hid), cs.reshape(b * n, hid), est.reshape(b * n, POSE_SIZE), horizon)
        pred = pred.reshape(b, n, horizon, POSE_SIZE)
        if return_features:
            return est, pred, feats
        return est, pred

    def forward(self, window: torch.Tensor, horizon: int = 10, teacher: Optional[torch.Tensor] = None,
                return_features: bool = False):
        """window (B, n, S, S) preprocessed slices -> estimates (B, n, 4), predictions (B, m, 4).

        The decoder runs free from the last encoder state (see ``_decode``).
        ``return_features`` also returns the spatial encoder's features (B, n, F) (training).
        """
        feats, hs, cs, est = self._encode(window)
        pred = self._decode(hs[:, -1], cs[:, -1], est[:, -1], horizon, teacher)
        if return_features:
            return est, pred, feats
        return est, pred


def randomize_for_test(net: DpmtNet, seed: int = 0) -> DpmtNet:
    """Random weights with non-trivial batch-norm statistics and PReLU slopes (tests only)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for block in net.cnn:
            fan_in = block.conv.weight[0].numel()
            block.conv.weight.normal_(0.0, math.sqrt(2.0 / fan_in), generator=g)
            block.conv.bias.uniform_(-0.1, 0.1, generator=g)
            n = block.bn.num_features
            block.bn.weight.copy_(torch.rand(n, generator=g) * 1.5 + 0.25)
            block.bn.bias.copy_(torch.randn(n, generator=g) * 0.1)
            block.bn.running_mean.copy_(torch.randn(n, generator=g) * 0.2)
            block.bn.running_var.copy_(torch.rand(n, generator=g) * 2.0 + 0.3)
            block.prelu.weight.copy_(torch.rand(n, generator=g) * 0.5 - 0.1)
    net.eval()
    return net


def load_checkpoint(path: str, map_location: str = "cpu"):
    """Returns (net, checkpoint dict). Accepts a trainer checkpoint ({'config', 'model'}),
    or {'config', 'state_dict'}."""
    ckpt = torch.load(path, map_location=map_location)
    if not isinstance(ckpt, dict) or "config" not in ckpt:
        raise ValueError(f"{path}: not a dpmt checkpoint (expected a dict with 'config')")
    cfg = ckpt["config"]
    if isinstance(cfg, str):
        cfg = json.loads(cfg)
    net = DpmtNet(ModelConfig.from_dict(cfg))
    state = ckpt.get("model", ckpt.get("state_dict"))
    net.load_state_dict(state)
    net.eval()
    return net, ckpt
