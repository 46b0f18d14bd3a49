"""Fitting the dynamics ensemble and improving the policy through the frozen model (paper eqs. 9 and 12).

All network inputs are divided by one scalar ``scale`` (nm), fixed from the first episode's observations,
so the networks see numbers of order one whatever the bench.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ...config import PO4AOConfig
from ...types import ProjectionFactors
from .buffer import EpisodeBuffer
from .models import DynamicsEnsemble, KLProjection, Policy


def shift_state(state: torch.Tensor, obs: torch.Tensor, action: torch.Tensor, k: int) -> torch.Tensor:
    """``s_{t+1}`` from ``s_t``, the new observation ``o_{t+1}`` and the action ``a_t`` (oldest dropped)."""
    o_block = torch.cat([state[:, 1:k], obs.unsqueeze(1)], dim=1)
    a_block = torch.cat([state[:, k + 1:], action.unsqueeze(1)], dim=1)
    return torch.cat([o_block, a_block], dim=1)


class ModelRolloutLoss:
    """Policy objective: roll the frozen ensemble ``H`` steps with the policy's own actions from sampled
    states (next state from the ensemble mean) and sum the predicted residual power ``||o_{t+1}||^2``.
    Gradients reach the policy only; the dynamics parameters are frozen for the duration."""

    def __init__(self, dynamics: DynamicsEnsemble, policy: Policy, horizon: int, action_penalty: float,
                 n_active: int) -> None:
        self.dynamics, self.policy = dynamics, policy
        self.horizon, self.action_penalty, self.n_active = horizon, action_penalty, n_active

    def __call__(self, state: torch.Tensor) -> torch.Tensor:
        k = self.policy.k
        total = state.new_zeros(())
        for _ in range(self.horizon):
            a = self.policy(state)
            o = self.dynamics(state, a)
            total = total + (o**2).sum(dim=(1, 2)).mean() / self.n_active
            if self.action_penalty:
                total = total + self.action_penalty * (a**2).sum(dim=(1, 2)).mean() / self.n_active
            state = shift_state(state, o, a, k)
        return total


@dataclass
class RoundStats:
    dynamics_loss: float
    policy_loss: float
    seconds: float


class PO4AOLearner:
    """The two learned models, their optimisers and the two training phases of Algorithm 1."""

    def __init__(self, cfg: PO4AOConfig, active_mask: np.ndarray, projection: ProjectionFactors,
                 seed: int = 0, device: str | torch.device = "cpu") -> None:
        self.cfg = cfg
        self.device = torch.device(device)
        torch.manual_seed(seed)
        n = active_mask.shape[0]
        mask = torch.as_tensor(active_mask, dtype=torch.float32)
        self.n_active = int(active_mask.sum())
        self.dynamics = DynamicsEnsemble(cfg.ensemble_size, cfg.history_obs, cfg.history_act, cfg.filters,
                                         cfg.layers, cfg.leaky_slope, mask).to(self.device)
        proj = KLProjection(torch.as_tensor(projection.left), torch.as_tensor(projection.right),
                            torch.as_tensor(np.flatnonzero(active_mask.ravel())), n, projection.complement)
        self.policy = Policy(cfg.history_obs, cfg.history_act, cfg.filters, cfg.layers, cfg.leaky_slope,
                             proj).to(self.device)
        self.dyn_opt = torch.optim.Adam(self.dynamics.parameters(), lr=cfg.dynamics_lr)
        self.pol_opt = torch.optim.Adam(self.policy.parameters(), lr=cfg.policy_lr)
        self.loss = ModelRolloutLoss(self.dynamics, self.policy, cfg.planning_horizon, cfg.action_penalty,
                                     self.n_active)
        self.scale = 0.0
        """Normalisation (nm) of every network input and output; set from the first episode."""

    def set_scale(self, observations: np.ndarray) -> None:
        mask = self.dynamics.mask[0, 0].cpu().numpy() > 0
        rms = float(np.sqrt(np.mean(np.asarray(observations)[:, mask] ** 2)))
        if not np.isfinite(rms) or rms <= 0:
            raise ValueError("observations: cannot set the PO4AO scale from non-finite or all-zero data")
        self.scale = rms

    def _t(self, x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(x / self.scale, dtype=torch.float32, device=self.device)

    def fit_dynamics(self, buffer: EpisodeBuffer, iterations: int | None = None) -> float:
        """Adam steps on the MSE of the predicted next observation, each member on its own bootstrap batch."""
        losses = []
        for _ in range(iterations or self.cfg.dynamics_iterations):
            b = buffer.sample_members(self.cfg.batch_size)
            pred = self.dynamics.forward_members(self._t(b.state), self._t(b.action))
            err = (pred - self._t(b.next_obs) * self.dynamics.mask) ** 2
            loss = err.sum(dim=(2, 3)).mean(dim=0).sum() / self.n_active
            self.dyn_opt.zero_grad(set_to_none=True)
            loss.backward()
            if self.cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(self.dynamics.parameters(), self.cfg.grad_clip)
            self.dyn_opt.step()
            losses.append(loss.item() / self.cfg.ensemble_size)
        return float(np.mean(losses))

    def improve_policy(self, buffer: EpisodeBuffer, iterations: int | None = None) -> float:
        """Adam steps on the policy through the frozen dynamics (Algorithm 1, lines 6-16)."""
        params = list(self.dynamics.parameters())
        flags = [p.requires_grad for p in params]
        for p in params:
            p.requires_grad_(False)
        losses = []
        try:
            for _ in range(iterations or self.cfg.policy_iterations):
                state = self._t(buffer.sample_states(self.cfg.batch_size))
                loss = self.loss(state)
                if not torch.isfinite(loss):
                    raise FloatingPointError("po4ao: the policy loss is not finite (diverging model or policy)")
                self.pol_opt.zero_grad(set_to_none=True)
                loss.backward()
                self.pol_opt.step()
                losses.append(loss.item() / self.cfg.planning_horizon)
        finally:
            for p, f in zip(params, flags):
                p.requires_grad_(f)
        return float(np.mean(losses))

    def train_round(self, buffer: EpisodeBuffer, handover: bool = False) -> RoundStats:
        """After an episode: fit the dynamics, then improve the policy. ``handover`` adds the longer
        round run once, after the last warm-up episode, before the policy first drives the loop."""
        import time

        t0 = time.perf_counter()
        self.dynamics.train()
        extra_d = self.cfg.handover_dynamics_iterations if handover else 0
        extra_p = self.cfg.handover_policy_iterations if handover else 0
        d = self.fit_dynamics(buffer, self.cfg.dynamics_iterations + extra_d)
        p = self.improve_policy(buffer, self.cfg.policy_iterations + extra_p)
        return RoundStats(d, p, time.perf_counter() - t0)
