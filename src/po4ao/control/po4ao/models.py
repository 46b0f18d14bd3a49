"""PO4AO networks: a batched ensemble of convolutional dynamics models and the KL-projected policy.

Tensors are ``(batch, channels, n, n)`` images on the actuator grid. The state channels are the last
``k`` observations then the last ``m`` actions, each block ordered oldest to newest.
"""

from __future__ import annotations

import itertools

import torch
from torch import nn


class EnsembleConv(nn.Module):
    """``E`` independent fully convolutional nets run as one grouped convolution stack.

    Member ``e`` reads channels ``[e*C_in, (e+1)*C_in)`` of the input and writes output channel ``e``.
    Every layer is a 3x3 convolution with padding 1; Leaky ReLU between layers.
    """

    def __init__(self, members: int, in_channels: int, filters: int, layers: int, leaky_slope: float) -> None:
        super().__init__()
        self.members, self.in_channels = members, in_channels
        widths = [in_channels] + [filters] * (layers - 1) + [1]
        self.convs = nn.ModuleList(
            nn.Conv2d(members * a, members * b, 3, padding=1, groups=members) for a, b in itertools.pairwise(widths)
        )
        self.act = nn.LeakyReLU(leaky_slope)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: (B, E*C_in, n, n) -> (B, E, n, n)."""
        for i, conv in enumerate(self.convs):
            x = conv(x)
            if i < len(self.convs) - 1:
                x = self.act(x)
        return x

    def member_forward(self, e: int, x: torch.Tensor) -> torch.Tensor:
        """Member ``e`` alone on (B, C_in, n, n), using its slice of the grouped weights (for tests)."""
        for i, conv in enumerate(self.convs):
            assert isinstance(conv, nn.Conv2d) and conv.bias is not None
            out_per = conv.out_channels // self.members
            w = conv.weight[e * out_per:(e + 1) * out_per]
            b = conv.bias[e * out_per:(e + 1) * out_per]
            x = nn.functional.conv2d(x, w, b, padding=1)
            if i < len(self.convs) - 1:
                x = self.act(x)
        return x


class DynamicsEnsemble(nn.Module):
    """Predicts ``o_{t+1}`` from ``(s_t, a_t)``; output masked to the active actuators.

    ``delay=0``: each member is a network of the whole state and action, as in the paper.

    ``delay`` ``d`` > 0: the calibrated loop is built in and the networks learn the turbulence. With a linear
    sensor, ``o_{t+1} = o_t - a_{t+1-d} + Δp_{t+1}``, where ``p`` is the pseudo-open-loop (POL) signal and
    ``Δp_j = o_j - o_{j-1} + a_{j-d}`` its increment, which no controller can change. Each member predicts
    ``Δp_{t+1}`` from the POL increments in the state and the newest observation ``o_t`` (for the sensor's
    own response to the residual it sees), and the action reaches the prediction only through the loop term,
    at the interaction matrix's -1.

    Why (measured at 9 mag on ``small``): under a feedback loop an action is nearly a linear function of the
    observations already in the state (``a_{t-1} = g o_{t-1}`` plus the warm-up's small exploration), so a
    network of the raw history can split a weight between an observation and the action made from it at
    will. The data do not say how; the held-out loss was the same (0.65 of the observation power) for fits
    whose response to ``a_t`` (which cannot reach the mirror by ``t+1``) was 0 or -0.3 and to ``a_{t-1}``
    -0.53 to -1. A policy optimised through such a model drove the bench away within a hundred frames of
    every hand-over. POL increments carry the same information without the ambiguity.
    """

    mask: torch.Tensor

    def __init__(self, members: int, k: int, m: int, filters: int, layers: int, leaky_slope: float,
                 mask: torch.Tensor, delay: int = 0) -> None:
        super().__init__()
        self.members, self.k, self.m, self.delay = members, k, m, int(delay)
        if self.delay:
            self.increments = min(k - 1, m - self.delay + 1)
            """POL increments in the state: ``Δp_j`` for the newest ``j = t, t-1, ...``."""
            if self.delay < 0 or self.increments < 1:
                raise ValueError(f"delay: {delay} frames need k >= 2 and m >= delay (k={k}, m={m})")
            channels = self.increments + 1
        else:
            channels = k + m + 1
        self.net = EnsembleConv(members, channels, filters, layers, leaky_slope)
        self.channels = channels
        self.register_buffer("mask", mask.to(torch.float32).reshape(1, 1, *mask.shape[-2:]))
        if self.delay:
            last = self.net.convs[-1]
            assert isinstance(last, nn.Conv2d) and last.bias is not None
            with torch.no_grad():
                last.weight.zero_()
                last.bias.zero_()

    def _action(self, state: torch.Tensor, action: torch.Tensor, age: int) -> torch.Tensor:
        """``a_{t-age}`` (``age`` >= 0) from the state's action block, or ``action`` itself for age 0."""
        return action if age == 0 else state[..., self.k + self.m - age, :, :]

    def inputs(self, state: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(network input (..., channels, n, n), loop term (..., n, n)) of ``state`` (..., k+m, n, n) and
        ``action`` (..., n, n)."""
        k, d = self.k, self.delay
        if not d:
            return torch.cat([state, action.unsqueeze(-3)], dim=-3), torch.zeros_like(action)
        o = state[..., :k, :, :]
        incs = [o[..., k - 1 - i, :, :] - o[..., k - 2 - i, :, :] + self._action(state, action, d + i)
                for i in range(self.increments)]
        loop = o[..., k - 1, :, :] - self._action(state, action, d - 1)
        return torch.stack([*incs, o[..., k - 1, :, :]], dim=-3), loop

    def forward_members(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Each member on its own input: ``state`` (B, E, k+m, n, n), ``action`` (B, E, n, n) -> (B, E, n, n)."""
        b, e, _, h, w = state.shape
        x, loop = self.inputs(state, action)
        return (self.net(x.reshape(b, e * self.channels, h, w)) + loop) * self.mask

    def members_on(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """All members on the same input: ``state`` (B, k+m, n, n), ``action`` (B, n, n) -> (B, E, n, n)."""
        x, loop = self.inputs(state, action)
        return (self.net(x.repeat(1, self.members, 1, 1)) + loop.unsqueeze(1)) * self.mask

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """All members on the same input, averaged: ``state`` (B, k+m, n, n), ``action`` (B, n, n) -> (B, n, n)."""
        return self.members_on(state, action).mean(dim=1)


class KLProjection(nn.Module):
    """Pupil-orthogonal projection onto the controlled KL modes, ``B^+ B``, as two thin products.

    ``P x = (x @ L) @ R`` with ``L = G K_c`` (n_act x n_c) and ``R = K_c^T`` (n_c x n_act), or, with
    ``complement``, ``P x = x - (x @ L) @ R`` with the filtered modes (and piston) in ``L`` and ``R``.
    """

    left: torch.Tensor
    right: torch.Tensor
    active_index: torch.Tensor

    def __init__(self, left: torch.Tensor, right: torch.Tensor, active_index: torch.Tensor, grid: tuple[int, int],
                 complement: bool = False) -> None:
        """``active_index``: the flat cell of each actuator of the vector (:attr:`ActuatorGrid.index`); ``grid``:
        the image's (ny, nx)."""
        super().__init__()
        self.complement = complement
        self.register_buffer("left", left.to(torch.float32))
        self.register_buffer("right", right.to(torch.float32))
        self.register_buffer("active_index", active_index.to(torch.long))
        self.grid = (int(grid[0]), int(grid[1]))

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        """(B, ny, nx) -> (B, ny, nx), projected and zero off the active actuators."""
        b = img.shape[0]
        flat = img.reshape(b, -1)
        vec = flat.index_select(1, self.active_index)
        proj = (vec @ self.left) @ self.right
        if self.complement:
            proj = vec - proj
        out = torch.zeros_like(flat)
        out.index_copy_(1, self.active_index, proj)
        return out.reshape(b, *self.grid)


class Policy(nn.Module):
    """``pi(s_t) = B^+ B (g o_t + F(s_t))``: the integrator's action on the newest observation plus the
    convolutional trunk's correction, projected on the controlled KL modes (masked).

    ``base_gain`` ``g`` is the tuned integrator gain (0 gives the paper's ``B^+ B F(s_t)``). The last layer
    of ``F`` starts at zero, so an untrained policy *is* the integrator: the hand-over starts on the data
    the models were fitted on, and learning moves the policy away from it one gradient step at a time.
    """

    base_gain: torch.Tensor

    def __init__(self, k: int, m: int, filters: int, layers: int, leaky_slope: float,
                 projection: KLProjection, base_gain: float = 0.0) -> None:
        super().__init__()
        self.k, self.m = k, m
        self.net = EnsembleConv(1, k + m, filters, layers, leaky_slope)
        self.projection = projection
        self.register_buffer("base_gain", torch.tensor(float(base_gain)))
        last = self.net.convs[-1]
        assert isinstance(last, nn.Conv2d) and last.bias is not None
        with torch.no_grad():
            if base_gain:
                last.weight.zero_()
            else:  # from scratch: start near zero action so the first rollouts are gentle
                last.weight.mul_(0.1)
            last.bias.zero_()

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        """(B, k+m, n, n) -> (B, n, n)."""
        return self.projection(self.net(state)[:, 0] + self.base_gain * state[:, self.k - 1])
