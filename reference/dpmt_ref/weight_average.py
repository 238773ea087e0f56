# SPDX-License-Identifier: Apache-2.0
"""The trainer's weight average (train.ema_decay): an exponential moving average of a network's
weights, updated after every step, scored by validation and shipped by the converter."""
from __future__ import annotations

import copy

import torch


class WeightAverage:
    """``state``: the average (a state_dict); ``network()``: a copy of the network holding it."""

    def __init__(self, net: torch.nn.Module, decay: float, state: dict | None = None):
        self.decay = float(decay)
        self.state = state if state is not None else {k: v.detach().clone() for k, v in net.state_dict().items()}
        self._net = copy.deepcopy(net)

    @torch.no_grad()
    def update(self, net: torch.nn.Module) -> None:
        d = self.decay
        for k, v in net.state_dict().items():
            if v.dtype.is_floating_point:
                self.state[k].mul_(d).add_(v, alpha=1.0 - d)
            else:  # BatchNorm's step counter
                self.state[k].copy_(v)

    def network(self) -> torch.nn.Module:
        self._net.load_state_dict(self.state)
        return self._net

    def cpu_state(self) -> dict:
        return {k: v.cpu() for k, v in self.state.items()}
