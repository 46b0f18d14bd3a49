"""The PO4AO controller in the loop: history ring buffers, preallocated tensors, inference mode."""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch

from po4ao.control.po4ao.models import Policy
from po4ao.loop import ActuatorGrid


class HistoryRing:
    """Last ``depth`` images, readable oldest to newest as one contiguous view without copying.

    Each push writes the image twice (at ``p`` and ``p + depth``), so ``data[p:p + depth]`` is always
    the ordered window: no roll, no concatenation, no allocation per step.
    """

    def __init__(self, depth: int, shape: tuple[int, int], device: torch.device) -> None:
        self.depth = depth
        self.data = torch.zeros((2 * depth, *shape), dtype=torch.float32, device=device)
        self.p = 0

    def push(self, img: torch.Tensor) -> None:
        self.data[self.p].copy_(img)
        self.data[self.p + self.depth].copy_(img)
        self.p = (self.p + 1) % self.depth

    def window(self) -> torch.Tensor:
        return self.data[self.p:self.p + self.depth]

    def clear(self) -> None:
        self.data.zero_()
        self.p = 0


@dataclass(frozen=True)
class PolicySnapshot:
    """One policy version as the learner hands it to the loop: weights (copied), scale (nm) and version.

    This is all that crosses from training to control, so a learner in another process (or on another
    machine) can hand over a policy the same way."""

    weights: dict[str, torch.Tensor]
    scale: float
    version: int

    @classmethod
    def of(cls, policy: torch.nn.Module, scale: float, version: int) -> PolicySnapshot:
        """``policy``'s weights, copied to the CPU."""
        return cls({k: v.detach().clone().cpu() for k, v in policy.state_dict().items()}, scale, version)


class PO4AOAgent:
    """Runs the policy at frame rate, on its own copy of the network. Implements
    :class:`~po4ao.control.Controller` and the supervisor's :class:`~po4ao.control.supervisor.Supervisable`.

    ``act(o_t)`` pushes ``o_t`` into the observation history, evaluates ``pi(s_t)`` and pushes the action.
    ``propose(o_t)`` / ``commit(a_t)`` split that step, so a supervisor can apply another action instead.
    ``observe(o_t, a_t)`` keeps the history up to date while another controller drives the loop
    (warm-up, settling, fallback), so the policy can take over at any frame.
    """

    def __init__(self, policy: Policy, scale: float, grid_shape: tuple[int, int],
                 device: str | torch.device = "cpu", version: int = 0) -> None:
        self.name = "po4ao"
        self.device = torch.device(device)
        self.policy = copy.deepcopy(policy).to(self.device).eval()
        self.scale = float(scale)
        self.version = int(version)
        self.k, self.m = policy.k, policy.m
        self.obs_ring = HistoryRing(self.k, grid_shape, self.device)
        self.act_ring = HistoryRing(self.m, grid_shape, self.device)
        self._input = torch.zeros((1, self.k + self.m, *grid_shape), dtype=torch.float32, device=self.device)
        self._staging = torch.zeros(grid_shape, dtype=torch.float32, device=self.device)

    def load(self, snapshot: PolicySnapshot) -> None:
        """Take a new policy version; the history is kept (re-expressed if the scale changed)."""
        if snapshot.scale != self.scale:
            # the rings hold normalised images: re-express them in the new scale
            for ring in (self.obs_ring, self.act_ring):
                ring.data.mul_(self.scale / snapshot.scale)
        self.policy.load_state_dict(snapshot.weights)
        self.scale = float(snapshot.scale)
        self.version = int(snapshot.version)

    def snapshot(self) -> PolicySnapshot:
        """The version this agent runs, copied: what drove the loop."""
        return PolicySnapshot.of(self.policy, self.scale, self.version)

    def reset(self) -> None:
        self.obs_ring.clear()
        self.act_ring.clear()

    def _push_np(self, ring: HistoryRing, img: np.ndarray) -> None:
        self._staging.copy_(torch.from_numpy(np.ascontiguousarray(img, dtype=np.float32)))
        self._staging.div_(self.scale)
        ring.push(self._staging)

    def observe(self, obs: np.ndarray, action: np.ndarray) -> None:
        self._push_np(self.obs_ring, obs)
        self._push_np(self.act_ring, action)

    @torch.inference_mode()
    def _evaluate(self) -> torch.Tensor:
        self._input[0, :self.k].copy_(self.obs_ring.window())
        self._input[0, self.k:].copy_(self.act_ring.window())
        return self.policy(self._input)[0]

    @torch.inference_mode()
    def step_normalised(self, obs: torch.Tensor) -> torch.Tensor:
        """Device-side step on a normalised observation image; returns the normalised action."""
        self.obs_ring.push(obs)
        a = self._evaluate()
        self.act_ring.push(a)
        return a

    def propose(self, obs: np.ndarray) -> np.ndarray:
        """``pi(s_t)`` in nm; ``o_t`` enters the history, the action waits for :meth:`commit`."""
        self._push_np(self.obs_ring, obs)
        return (self._evaluate() * self.scale).cpu().numpy()

    def commit(self, action: np.ndarray) -> None:
        """The action applied for the last proposal (the proposal itself or a fallback's)."""
        self._push_np(self.act_ring, action)

    def act(self, obs: np.ndarray) -> np.ndarray:
        out = self.propose(obs)
        if not np.all(np.isfinite(out)):
            raise FloatingPointError("po4ao: the policy produced NaN or infinite commands")
        self.commit(out)
        return out


class RealTimePipeline:
    """Signal vector -> reconstruction -> grid image -> policy -> KL projection -> command image, all on one
    device with preallocated tensors: what a real-time computer would run each frame (used by the
    latency benchmark)."""

    def __init__(self, agent: PO4AOAgent, reconstructor: np.ndarray, grid: ActuatorGrid) -> None:
        """``reconstructor``: signals -> command units (the loop model's); ``grid``: its actuator grid."""
        self.agent = agent
        dev = agent.device
        self.rec = torch.as_tensor(reconstructor / agent.scale, dtype=torch.float32, device=dev)
        self.index = torch.as_tensor(grid.index, device=dev)
        self.shape = grid.shape
        self._obs = torch.zeros(grid.mask.size, dtype=torch.float32, device=dev)
        self._vec = torch.zeros(self.rec.shape[0], dtype=torch.float32, device=dev)

    @torch.inference_mode()
    def __call__(self, signal: torch.Tensor) -> torch.Tensor:
        torch.mv(self.rec, signal, out=self._vec)
        self._obs.index_copy_(0, self.index, self._vec)
        return self.agent.step_normalised(self._obs.view(*self.shape))
