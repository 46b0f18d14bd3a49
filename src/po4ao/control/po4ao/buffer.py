"""Episode data set: windows sampled inside one episode, never across a boundary; per-member bootstrap."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Batch(NamedTuple):
    """A mini-batch of transitions (numpy, float32, raw units)."""

    state: np.ndarray
    """(..., k+m, n, n): observations o_{t-k+1..t} then actions a_{t-m..t-1}, oldest first in each block."""
    action: np.ndarray
    """(..., n, n): a_t."""
    next_obs: np.ndarray
    """(..., n, n): o_{t+1}."""


class EpisodeBuffer:
    """Stores whole episodes: ``obs`` (T+1, n, n) = o_0..o_T and ``act`` (T, n, n) = a_0..a_{T-1}.

    A window at time t needs ``t >= max(k-1, m)`` (history inside the episode) and ``t <= T-1`` (a next
    observation). A share ``validation_fraction`` of every episode's windows is held out (the validation
    loss and the hand-over check use them; no fit does). Each ensemble member draws its own bootstrap sample
    (with replacement) of every new episode's other windows, so each member sees a different subset.
    """

    def __init__(self, k: int, m: int, members: int, capacity_episodes: int = 0, seed: int = 0,
                 validation_fraction: float = 0.0) -> None:
        self.k, self.m, self.members = k, m, members
        self.capacity = capacity_episodes
        self.validation_fraction = validation_fraction
        self.rng = np.random.default_rng(seed)
        self.obs: list[np.ndarray] = []
        self.act: list[np.ndarray] = []
        self.ids: list[int] = []
        self._next_id = 0
        self._boot: list[list[np.ndarray]] = [[] for _ in range(members)]
        self._val: list[np.ndarray] = []
        """Per episode: the held-out window times."""

    @property
    def t_min(self) -> int:
        return max(self.k - 1, self.m)

    def __len__(self) -> int:
        return len(self.obs)

    @property
    def n_windows(self) -> int:
        return sum(o.shape[0] - 1 - self.t_min for o in self.obs)

    def add_episode(self, obs: np.ndarray, act: np.ndarray) -> None:
        obs = np.asarray(obs, dtype=np.float32)
        act = np.asarray(act, dtype=np.float32)
        if obs.shape[0] != act.shape[0] + 1:
            raise ValueError(f"episode: need T+1 observations for T actions, got {obs.shape[0]} and {act.shape[0]}")
        if obs.shape[0] - 1 <= self.t_min:
            raise ValueError(f"episode: {act.shape[0]} frames is too short for k={self.k}, m={self.m}")
        if not (np.all(np.isfinite(obs)) and np.all(np.isfinite(act))):
            raise ValueError("episode: contains NaN or infinite values")
        eid = self._next_id
        self._next_id += 1
        self.obs.append(obs)
        self.act.append(act)
        self.ids.append(eid)
        ts = np.arange(self.t_min, act.shape[0])
        held = self.rng.random(ts.size) < self.validation_fraction
        if self.validation_fraction and not held.any():
            held[self.rng.integers(ts.size)] = True
        self._val.append(ts[held])
        ts = ts[~held]
        for e in range(self.members):
            pick = self.rng.choice(ts, size=ts.size, replace=True)
            self._boot[e].append(np.stack([np.full(ts.size, eid), pick], axis=1))
        if self.capacity and len(self.obs) > self.capacity:
            self.obs.pop(0)
            self.act.pop(0)
            self.ids.pop(0)
            self._val.pop(0)
            for e in range(self.members):
                self._boot[e].pop(0)

    def _window(self, eid: int, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        i = self.ids.index(eid)
        o, a = self.obs[i], self.act[i]
        state = np.concatenate([o[t - self.k + 1:t + 1], a[t - self.m:t]], axis=0)
        return state, a[t], o[t + 1]

    def windows(self, pairs: np.ndarray) -> Batch:
        """Gather windows for an array of (episode_id, t) pairs."""
        parts = [self._window(int(e), int(t)) for e, t in pairs.reshape(-1, 2)]
        s, a, o = (np.stack(x) for x in zip(*parts))
        return Batch(s, a, o)

    def all_pairs(self) -> np.ndarray:
        """Every (episode_id, t) that is not held out."""
        out = []
        for eid, o, val in zip(self.ids, self.obs, self._val):
            ts = np.setdiff1d(np.arange(self.t_min, o.shape[0] - 1), val)
            out.append(np.stack([np.full(ts.size, eid), ts], axis=1))
        return np.concatenate(out)

    def validation_pairs(self) -> np.ndarray:
        """The held-out (episode_id, t) of all episodes, oldest first; (0, 2) if none."""
        parts = [np.stack([np.full(v.size, eid), v], axis=1) for eid, v in zip(self.ids, self._val) if v.size]
        return np.concatenate(parts) if parts else np.zeros((0, 2), dtype=np.int64)

    def sample_members(self, batch_size: int) -> Batch:
        """One batch per member from its bootstrap sample: arrays shaped (B, E, ...)."""
        pairs = []
        for e in range(self.members):
            boot = np.concatenate(self._boot[e])
            pairs.append(boot[self.rng.integers(0, len(boot), batch_size)])
        stacked = np.stack(pairs, axis=1)  # (B, E, 2)
        flat = self.windows(stacked)
        b, e = batch_size, self.members
        return Batch(*(x.reshape(b, e, *x.shape[1:]) for x in flat))

    def sample_states(self, batch_size: int) -> np.ndarray:
        """Initial states for policy optimisation, uniformly over all windows: (B, k+m, n, n)."""
        pairs = self.all_pairs()
        return self.windows(pairs[self.rng.integers(0, len(pairs), batch_size)]).state

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays for saving (no pickles)."""
        out: dict[str, np.ndarray] = {"ids": np.asarray(self.ids, dtype=np.int64),
                                      "next_id": np.asarray(self._next_id)}
        for i, eid in enumerate(self.ids):
            out[f"obs_{eid}"] = self.obs[i]
            out[f"act_{eid}"] = self.act[i]
            out[f"val_{eid}"] = self._val[i]
            for e in range(self.members):
                out[f"boot_{eid}_{e}"] = self._boot[e][i]
        return out

    def load_arrays(self, data: dict[str, np.ndarray], grid: tuple[int, ...] | None = None) -> None:
        """Restore from :meth:`to_arrays`, checking every array (shape, type, finite, indices in range);
        raises ``ValueError`` naming the array (``KeyError`` for a missing one)."""
        ids = np.asarray(data["ids"])
        if ids.ndim != 1 or ids.dtype.kind not in "iu" or len(set(ids.tolist())) != len(ids) or (ids < 0).any():
            raise ValueError("ids: must be distinct non-negative integers")
        next_id = np.asarray(data["next_id"])
        if next_id.shape != () or next_id.dtype.kind not in "iu" or (len(ids) and int(next_id) <= ids.max()):
            raise ValueError("next_id: must be an integer above every id")
        obs_l, act_l, val_l = [], [], []
        boot_l: list[list[np.ndarray]] = [[] for _ in range(self.members)]
        for eid in ids.tolist():
            obs, act = np.asarray(data[f"obs_{eid}"]), np.asarray(data[f"act_{eid}"])
            for name, arr in ((f"obs_{eid}", obs), (f"act_{eid}", act)):
                if arr.dtype.kind != "f" or arr.ndim != 3 or (grid is not None and arr.shape[1:] != tuple(grid)):
                    raise ValueError(f"{name}: expected float frames of shape (T, *{grid}), got {arr.dtype} {arr.shape}")
                if not np.isfinite(arr).all():
                    raise ValueError(f"{name}: holds NaN or infinite values")
            if obs.shape[0] != act.shape[0] + 1:
                raise ValueError(f"obs_{eid}: {obs.shape[0]} frames for {act.shape[0]} actions (expected one more)")
            lo, hi = self.t_min, act.shape[0] - 1
            val = np.asarray(data[f"val_{eid}"])
            if val.ndim != 1 or val.dtype.kind not in "iu" or (val.size and (val.min() < lo or val.max() > hi)):
                raise ValueError(f"val_{eid}: must be window times in [{lo}, {hi}]")
            for e in range(self.members):
                b = np.asarray(data[f"boot_{eid}_{e}"])
                if b.ndim != 2 or b.shape[1:] != (2,) or b.dtype.kind not in "iu" or (b.size and (
                        (b[:, 0] != eid).any() or b[:, 1].min() < lo or b[:, 1].max() > hi)):
                    raise ValueError(f"boot_{eid}_{e}: must be (episode {eid}, time in [{lo}, {hi}]) pairs")
            obs_l.append(obs.astype(np.float32))
            act_l.append(act.astype(np.float32))
            val_l.append(np.asarray(data[f"val_{eid}"], dtype=np.int64))
            for e in range(self.members):
                boot_l[e].append(np.asarray(data[f"boot_{eid}_{e}"], dtype=np.int64))
        self.obs, self.act, self.ids = obs_l, act_l, [int(i) for i in ids.tolist()]
        self._val, self._boot = val_l, boot_l
        self._next_id = int(next_id)
