"""Fitting the dynamics ensemble and improving the policy through the frozen model (paper eqs. 9 and 12).

All network inputs are divided by one scalar ``scale`` (nm), fixed from the first episode's observations,
so the networks see numbers of order one whatever the bench.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from po4ao.config import PO4AOConfig
from po4ao.control.po4ao.agent import PolicySnapshot
from po4ao.control.po4ao.buffer import EpisodeBuffer
from po4ao.control.po4ao.models import DynamicsEnsemble, KLProjection, Policy
from po4ao.loop import ActuatorGrid, ProjectionFactors
from po4ao.loop.model import power_operator


def shift_state(state: torch.Tensor, obs: torch.Tensor, action: torch.Tensor, k: int) -> torch.Tensor:
    """``s_{t+1}`` from ``s_t``, the new observation ``o_{t+1}`` and the action ``a_t`` (oldest dropped)."""
    o_block = torch.cat([state[:, 1:k], obs.unsqueeze(1)], dim=1)
    a_block = torch.cat([state[:, k + 1:], action.unsqueeze(1)], dim=1)
    return torch.cat([o_block, a_block], dim=1)


class ResidualPower:
    """The power of a batch of images ``(B, ny, nx) -> (B,)``, normalised per actuator: ``v^T W v / n_act`` over the
    actuator vector ``v`` (``W`` the loop model's metric, trace ``n_act``), or ``||v||^2 / n_act`` (the paper's).

    ``W`` is held as the loop model holds it (:func:`po4ao.loop.model.power_operator`: a sparse CSR tensor where it
    is large and sparse, else dense), so the policy minimises the power the supervisor and the tuners measure."""

    def __init__(self, index: torch.Tensor, n_active: int, metric: np.ndarray | None, device: torch.device) -> None:
        self.index = index.to(device)
        self.n_active = n_active
        self.w: torch.Tensor | None = None
        if metric is not None:
            op = power_operator(np.asarray(metric, dtype=np.float64))
            if not isinstance(op, np.ndarray):
                import warnings

                m = op.astype(np.float32)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", UserWarning)  # torch's sparse CSR is marked beta
                    self.w = torch.sparse_csr_tensor(torch.tensor(m.indptr), torch.tensor(m.indices),
                                                     torch.tensor(m.data), size=m.shape, device=device)
            else:
                self.w = torch.tensor(op, dtype=torch.float32, device=device)

    def __call__(self, img: torch.Tensor) -> torch.Tensor:
        if self.w is None:
            return (img**2).sum(dim=(-2, -1)) / self.n_active
        v = img.reshape(img.shape[0], -1).index_select(1, self.index)
        return ((self.w @ v.T).T * v).sum(dim=1) / self.n_active


class ModelRolloutLoss:
    """Policy objective: roll the frozen ensemble ``H`` steps with the policy's own actions from sampled
    states (next state from the ensemble mean) and sum the predicted residual power ``||o_{t+1}||^2``,
    plus ``disagreement_penalty`` times the members' variance of that prediction (large where the models
    have seen no data, so the policy is not rewarded for exploiting their errors there).
    Gradients reach the policy only; the dynamics parameters are frozen for the duration.

    ``noise_std`` (an ``(n, n)`` map, normalised units, or None): the observation that enters the next
    state is the ensemble mean plus Gaussian noise of that per-actuator standard deviation. The ensemble
    predicts the *expected* next observation; a measured one also carries photon noise and what the
    model cannot predict. Without this the policy is optimised, from the second model step on, on
    states far less noisy than the bench's, learns to trust its newest observations as if they were
    noise-free, and amplifies the sensor noise once it drives the loop (measured at 9 mag). The loss is
    still the power of the mean prediction: the added noise is no part of what the policy controls.
    """

    def __init__(self, dynamics: DynamicsEnsemble, policy: Policy, horizon: int, action_penalty: float,
                 n_active: int, disagreement_penalty: float = 0.0, power: ResidualPower | None = None) -> None:
        self.dynamics, self.policy = dynamics, policy
        self.horizon, self.action_penalty, self.n_active = horizon, action_penalty, n_active
        self.disagreement_penalty = disagreement_penalty
        self.power = power
        """The residual's power (None: the paper's ``||o||^2 / n_act``)."""
        self.noise_std: torch.Tensor | None = None

    def __call__(self, state: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        return self.rollout(state, self.policy, generator)[0]

    def rollout(self, state: torch.Tensor, policy: Callable[[torch.Tensor], torch.Tensor],
                generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(loss, predicted residual power per step and sample (H, B)) of ``policy`` from ``state``.
        ``generator`` draws the observation noise (the global generator if None)."""
        k = self.policy.k
        total = state.new_zeros(())
        powers = []
        noise = None
        if self.noise_std is not None:
            shape = (self.horizon, *state[:, 0].shape)
            noise = torch.randn(shape, generator=generator, device=state.device) * self.noise_std
        for step in range(self.horizon):
            a = policy(state)
            members = self.dynamics.members_on(state, a)
            o = members.mean(dim=1)
            power = self.power(o) if self.power is not None else (o**2).sum(dim=(1, 2)) / self.n_active
            powers.append(power)
            total = total + power.mean()
            if self.disagreement_penalty and members.shape[1] > 1:
                spread = members.var(dim=1).sum(dim=(1, 2)) / self.n_active
                total = total + self.disagreement_penalty * spread.mean()
            if self.action_penalty:
                total = total + self.action_penalty * (a**2).sum(dim=(1, 2)).mean() / self.n_active
            state = shift_state(state, o if noise is None else o + noise[step], a, k)
        return total, torch.stack(powers)


@dataclass
class HandoverCheck:
    """The model's verdict on a policy version, on held-out windows."""

    policy_power: float
    """Predicted residual power (normalised units), mean over the horizon and the windows, under the policy."""
    integrator_power: float
    """The same under the integrator ``a = g o_t`` through the same models."""
    passed: bool

    @property
    def ratio(self) -> float:
        return self.policy_power / self.integrator_power if self.integrator_power > 0 else float("inf")


@dataclass
class RoundStats:
    dynamics_loss: float
    policy_loss: float
    seconds: float
    validation_loss: list[float] = field(default_factory=list)
    """Held-out loss of each ensemble member after the fit."""
    events: list[str] = field(default_factory=list)
    """Rollbacks and other things that went wrong, with their reasons."""
    check: HandoverCheck | None = None
    version: int = 0
    """The policy version after this round."""


class PO4AOLearner:
    """The two learned models, their optimisers and the two training phases of Algorithm 1.

    Robustness: every round starts from a saved copy of the last good state; a non-finite loss or weight
    restores it (for the model that failed) and the round carries on with the other phase, the reason in
    :attr:`RoundStats.events`. Each successful policy update makes a new *version*, checked against the
    integrator on held-out windows before the loop is offered it (:meth:`check_handover`).
    """

    def __init__(self, cfg: PO4AOConfig, grid: ActuatorGrid, projection: ProjectionFactors,
                 seed: int = 0, device: str | torch.device = "cpu", base_gain: float = 0.0, delay: int = 0,
                 metric: np.ndarray | None = None) -> None:
        """``delay``: the loop's delay in frames, for the dynamics' built-in loop (``po4ao.dynamics_input``).
        ``metric``: the loop model's inner product normalised to trace ``n_act``
        (:meth:`~po4ao.loop.LoopModel.metric`), the policy's objective with ``po4ao.objective = model``.
        ``seed`` fixes the networks' initial weights and the learner's own random draws (its
        :attr:`generator`); the global generators are left alone."""
        self.spec = {"cfg": cfg, "grid": grid, "projection": projection, "seed": seed, "device": str(device),
                     "base_gain": base_gain, "delay": delay, "metric": metric}
        """The arguments this learner was made with: a copy of it (in a learner process) is made from them."""
        self.cfg = cfg
        self.device = torch.device(device)
        self.grid = grid
        mask = torch.tensor(grid.mask, dtype=torch.float32)
        self.n_active = grid.n_active
        self.generator = torch.Generator(self.device).manual_seed(int(seed) + 1)
        """The learner's draws (the rollouts' observation noise)."""
        self.base_gain = float(base_gain)
        with torch.random.fork_rng(devices=[]):  # initial weights from the seed, the global state untouched
            torch.manual_seed(seed)
            self.dynamics = DynamicsEnsemble(cfg.ensemble_size, cfg.history_obs, cfg.history_act, cfg.filters,
                                             cfg.layers, cfg.leaky_slope, mask,
                                             delay if cfg.dynamics_input == "pol" else 0).to(self.device)
            proj = KLProjection(torch.as_tensor(projection.left), torch.as_tensor(projection.right),
                                torch.tensor(grid.index), grid.shape, projection.complement)
            self.policy = Policy(cfg.history_obs, cfg.history_act, cfg.filters, cfg.layers, cfg.leaky_slope,
                                 proj, base_gain=self.base_gain if cfg.policy_base == "integrator" else 0.0
                                 ).to(self.device)
        self.dyn_opt = torch.optim.Adam(self.dynamics.parameters(), lr=cfg.dynamics_lr)
        self.pol_opt = torch.optim.Adam(self.policy.parameters(), lr=cfg.policy_lr)
        power = None
        if cfg.objective == "model" and metric is not None:
            power = ResidualPower(torch.tensor(grid.index), self.n_active, metric, self.device)
        self.loss = ModelRolloutLoss(self.dynamics, self.policy, cfg.planning_horizon, cfg.action_penalty,
                                     self.n_active, cfg.disagreement_penalty, power)
        self.scale = 0.0
        """Normalisation (nm) of every network input and output; set from the first episode."""
        self.version = 0
        """Policy version: incremented by every successful policy update."""
        self.mark_good()

    # -- state ------------------------------------------------------------------------------------------
    @staticmethod
    def _save(model: torch.nn.Module, opt: torch.optim.Optimizer) -> tuple[dict, dict]:
        return copy.deepcopy(model.state_dict()), copy.deepcopy(opt.state_dict())

    @staticmethod
    def _restore(model: torch.nn.Module, opt: torch.optim.Optimizer, saved: tuple[dict, dict]) -> None:
        model.load_state_dict(saved[0])
        opt.load_state_dict(copy.deepcopy(saved[1]))

    @staticmethod
    def _finite(model: torch.nn.Module) -> bool:
        return all(bool(torch.isfinite(p).all()) for p in model.parameters())

    def mark_good(self) -> None:
        """Make the current weights the state a later failure rolls back to (also after loading)."""
        self._good_dynamics = self._save(self.dynamics, self.dyn_opt)
        self._good_policy = self._save(self.policy, self.pol_opt)

    def state(self) -> dict[str, object]:
        """Everything a copy of this learner needs to go on where it stands (weights, optimisers, the generator,
        the scale, the version, the rollouts' noise), on the CPU."""
        def cpu(tree: object) -> object:
            if isinstance(tree, torch.Tensor):
                return tree.detach().cpu().clone()
            if isinstance(tree, dict):
                return {k: cpu(v) for k, v in tree.items()}
            if isinstance(tree, (list, tuple)):
                return type(tree)(cpu(v) for v in tree)
            return copy.deepcopy(tree)

        return {"policy": cpu(self.policy.state_dict()), "dynamics": cpu(self.dynamics.state_dict()),
                "policy_optimizer": cpu(self.pol_opt.state_dict()), "dynamics_optimizer": cpu(self.dyn_opt.state_dict()),
                "generator": self.generator.get_state(), "generator_device": self.generator.device.type, "scale": self.scale, "version": self.version,
                "noise_std": None if self.loss.noise_std is None else self.loss.noise_std.cpu().clone()}

    def load_state(self, state: dict) -> None:
        """Go on from :meth:`state` (another copy's); it becomes the state a later failure rolls back to."""
        self.policy.load_state_dict(state["policy"])
        self.dynamics.load_state_dict(state["dynamics"])
        self.pol_opt.load_state_dict(state["policy_optimizer"])
        self.dyn_opt.load_state_dict(state["dynamics_optimizer"])
        if state.get("generator_device") == self.generator.device.type:  # a state of another device's kind differs
            self.generator.set_state(state["generator"])
        self.scale, self.version = float(state["scale"]), int(state["version"])
        noise = state["noise_std"]
        self.loss.noise_std = None if noise is None else noise.to(self.device)
        self.mark_good()

    def snapshot(self) -> PolicySnapshot:
        """The current policy version, copied, for an agent (possibly in another process)."""
        return PolicySnapshot.of(self.policy, self.scale, self.version)

    def set_scale(self, observations: np.ndarray) -> None:
        """The networks' unit: the RMS of ``observations`` ((T, ny, nx) images) over the valid actuators."""
        rms = float(np.sqrt(np.mean(self.grid.to_vector(np.asarray(observations, dtype=np.float64)) ** 2)))
        if not np.isfinite(rms) or rms <= 0:
            raise ValueError("observations: cannot set the PO4AO scale from non-finite or all-zero data")
        self.scale = rms

    def _t(self, x: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Raw units -> the networks' (divided by :attr:`scale`), float32 on the training device."""
        if isinstance(x, torch.Tensor):
            return (x.to(self.device, torch.float32) / self.scale)
        return torch.as_tensor(x / self.scale, dtype=torch.float32, device=self.device)

    # -- the two phases ---------------------------------------------------------------------------------
    def _dynamics_loss(self, state: np.ndarray | torch.Tensor, action: np.ndarray | torch.Tensor,
                       next_obs: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Per-member mean over the batch of the normalised squared error: ``(E,)``."""
        pred = self.dynamics.forward_members(self._t(state), self._t(action))
        err = (pred - self._t(next_obs) * self.dynamics.mask) ** 2
        return err.sum(dim=(2, 3)).mean(dim=0) / self.n_active

    def fit_dynamics(self, buffer: EpisodeBuffer, iterations: int | None = None) -> float:
        """Adam steps on the MSE of the predicted next observation, each member on its own bootstrap batch."""
        losses = []
        for _ in range(iterations or self.cfg.dynamics_iterations):
            b = buffer.sample_members(self.cfg.batch_size)
            loss = self._dynamics_loss(b.state, b.action, b.next_obs).sum()
            if not torch.isfinite(loss):
                raise FloatingPointError(f"the dynamics loss is not finite ({loss.item()})")
            self.dyn_opt.zero_grad(set_to_none=True)
            loss.backward()
            if self.cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(self.dynamics.parameters(), self.cfg.grad_clip)
            self.dyn_opt.step()
            losses.append(loss.item() / self.cfg.ensemble_size)
        if not self._finite(self.dynamics):
            raise FloatingPointError("the dynamics weights are not finite")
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
                loss = self.loss(state, self.generator)
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"the policy loss is not finite ({loss.item()})")
                self.pol_opt.zero_grad(set_to_none=True)
                loss.backward()
                self.pol_opt.step()
                losses.append(loss.item() / self.cfg.planning_horizon)
        finally:
            for p, f in zip(params, flags):
                p.requires_grad_(f)
        if not self._finite(self.policy):
            raise FloatingPointError("the policy weights are not finite")
        return float(np.mean(losses))

    @torch.no_grad()
    def validation_loss(self, buffer: EpisodeBuffer, max_windows: int = 256) -> list[float]:
        """Held-out loss of each member on the newest episodes' validation windows (empty if none)."""
        pairs = buffer.validation_pairs()[-max_windows:]
        if not len(pairs):
            return []
        b = buffer.windows(pairs)
        e = self.cfg.ensemble_size
        rep = (lambda x: x.unsqueeze(1).expand(-1, e, *x.shape[1:]))
        return [float(v) for v in self._dynamics_loss(rep(b.state), rep(b.action), rep(b.next_obs))]

    @torch.no_grad()
    def estimate_observation_noise(self, buffer: EpisodeBuffer, max_windows: int = 1024) -> torch.Tensor | None:
        """Per-actuator std (normalised units) of the ensemble mean's error on the held-out windows: the part
        of the next observation the models cannot predict (sensor noise, model error). None without windows."""
        pairs = buffer.validation_pairs()[-max_windows:]
        if len(pairs) < 2:
            return None
        b = buffer.windows(pairs)
        err = self.dynamics(self._t(b.state), self._t(b.action)) - self._t(b.next_obs) * self.dynamics.mask[0]
        std = err.pow(2).mean(dim=0).sqrt() * self.dynamics.mask[0, 0]
        return std if bool(torch.isfinite(std).all()) else None

    @torch.no_grad()
    def check_handover(self, buffer: EpisodeBuffer, max_windows: int = 256) -> HandoverCheck | None:
        """Predicted residual power of the policy and of the integrator over the horizon from held-out
        windows, through the same models; passed if the policy's is below ``(1 - handover_margin)`` times
        the integrator's. None when there are no held-out windows or no integrator gain."""
        pairs = buffer.validation_pairs()[-max_windows:]
        if not len(pairs) or not self.base_gain:
            return None
        state = self._t(buffer.windows(pairs).state)
        k, g = self.policy.k, self.base_gain
        proj = self.policy.projection
        def predicted(policy: Callable[[torch.Tensor], torch.Tensor]) -> float:
            # the same noise draws for both (common random numbers), the same on every call
            return self.loss.rollout(state, policy, torch.Generator(self.device).manual_seed(0))[1].mean().item()

        pol, integ = predicted(self.policy), predicted(lambda s: proj(g * s[:, k - 1]))
        passed = bool(np.isfinite(pol) and pol < (1 - self.cfg.handover_margin) * integ)
        return HandoverCheck(pol, integ, passed)

    def train_round(self, buffer: EpisodeBuffer, handover: bool = False) -> RoundStats:
        """After an episode: fit the dynamics, then improve the policy, each rolled back to its last good
        state if it fails. ``handover`` adds the longer round run once, after the last warm-up episode."""
        t0 = time.perf_counter()
        self.dynamics.train()
        events: list[str] = []
        extra_d = self.cfg.handover_dynamics_iterations if handover else 0
        extra_p = self.cfg.handover_policy_iterations if handover else 0
        d = p = float("nan")
        try:
            d = self.fit_dynamics(buffer, self.cfg.dynamics_iterations + extra_d)
            self._good_dynamics = self._save(self.dynamics, self.dyn_opt)
        except FloatingPointError as exc:
            self._restore(self.dynamics, self.dyn_opt, self._good_dynamics)
            events.append(f"dynamics rolled back to the last good state: {exc}")
        if self.cfg.rollout_noise:
            self.loss.noise_std = self.estimate_observation_noise(buffer)
        try:
            p = self.improve_policy(buffer, self.cfg.policy_iterations + extra_p)
            self._good_policy = self._save(self.policy, self.pol_opt)
            self.version += 1
        except FloatingPointError as exc:
            self._restore(self.policy, self.pol_opt, self._good_policy)
            events.append(f"policy rolled back to the last good state: {exc}")
        stats = RoundStats(d, p, 0.0, self.validation_loss(buffer), events, self.check_handover(buffer),
                           self.version)
        stats.seconds = time.perf_counter() - t0
        return stats
