"""Episode data set: windows sampled inside one episode, never across a boundary; per-member bootstrap."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch


class Split(NamedTuple):
    """How one episode is used: its id, its held-out window times and each member's bootstrap window times."""

    episode_id: int
    val: np.ndarray
    boots: list[np.ndarray]



class Batch(NamedTuple):
    """A mini-batch of transitions (float32 tensors on the data set's device, raw units)."""

    state: torch.Tensor
    """(..., k+m, n, n): observations o_{t-k+1..t} then actions a_{t-m..t-1}, oldest first in each block."""
    action: torch.Tensor
    """(..., n, n): a_t."""
    next_obs: torch.Tensor
    """(..., n, n): o_{t+1}."""


class _Frames:
    """A growable stack of images, one preallocated tensor on a device (doubling when full)."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.data: torch.Tensor | None = None
        self.used = 0

    def append(self, frames: np.ndarray) -> int:
        """Copy ``frames`` (F, ny, nx) in; returns the row of the first."""
        n = frames.shape[0]
        if self.data is None or self.data.shape[1:] != frames.shape[1:]:
            if self.data is not None and self.used:
                raise ValueError(f"episode: frames of shape {frames.shape[1:]}, the data set holds "
                                 f"{tuple(self.data.shape[1:])}")
            self.data = torch.empty((max(n, 1), *frames.shape[1:]), dtype=torch.float32, device=self.device)
        if self.used + n > self.data.shape[0]:
            grown = torch.empty((max(2 * self.data.shape[0], self.used + n), *self.data.shape[1:]),
                                dtype=torch.float32, device=self.device)
            grown[:self.used].copy_(self.data[:self.used])
            self.data = grown
        self.data[self.used:self.used + n].copy_(torch.from_numpy(frames))
        self.used += n
        return self.used - n

    def drop_front(self, n: int) -> None:
        """Forget the first ``n`` rows (the others move to the front, ``n`` rows at a time: no block overlaps its
        destination, and no temporary of the whole store is made)."""
        assert self.data is not None
        for i in range(0, self.used - n, n):
            m = min(n, self.used - n - i)
            self.data[i:i + m].copy_(self.data[i + n:i + n + m])
        self.used -= n

    def rows(self, start: int, n: int) -> np.ndarray:
        """A copy of rows ``start .. start + n``."""
        assert self.data is not None
        return self.data[start:start + n].cpu().numpy().copy()


class EpisodeBuffer:
    """Stores whole episodes: ``obs`` (T+1, n, n) = o_0..o_T and ``act`` (T, n, n) = a_0..a_{T-1}.

    The frames live in two preallocated tensors on ``device`` (the training device: a batch is gathered there
    by index, nothing is uploaded per step). A window at time t needs ``t >= max(k-1, m)`` (history inside the
    episode) and ``t <= T-1`` (a next observation). A share ``validation_fraction`` of every episode's windows is
    held out (the validation loss and the hand-over check use them; no fit does). Each ensemble member draws its
    own bootstrap sample (with replacement) of every new episode's other windows, so each member sees a different
    subset. Sampling draws from :attr:`rng` (numpy), so the same seed gives the same batches on every device.
    """

    def __init__(self, k: int, m: int, members: int, capacity_episodes: int = 0, seed: int = 0,
                 validation_fraction: float = 0.0, device: str | torch.device = "cpu") -> None:
        self.k, self.m, self.members = k, m, members
        self.capacity = capacity_episodes
        self.validation_fraction = validation_fraction
        self.device = torch.device(device)
        self.rng = np.random.default_rng(seed)
        self._obs, self._act = _Frames(self.device), _Frames(self.device)
        self.ids: list[int] = []
        self.saved_files: dict[int, tuple[int, int, int]] = {}
        """The episode files this data set's last checkpoint wrote (episode id -> inode, size, modification time): the
        next checkpoint links those, unchanged, and writes the rest (:func:`po4ao.control.po4ao.files.save_checkpoint`).
        In memory only: a data set read back from a checkpoint writes each of its episodes once more at its first."""
        self._lengths: list[int] = []
        """Per episode: its number of actions T."""
        self._start = np.zeros((0, 3), dtype=np.int64)
        """Per episode id: its first row in the observation and the action tensors, and its T (-1: not held)."""
        self._next_id = 0
        self._boot: list[list[np.ndarray]] = [[] for _ in range(members)]
        self._val: list[np.ndarray] = []
        """Per episode: the held-out window times."""

    @property
    def t_min(self) -> int:
        return max(self.k - 1, self.m)

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def next_id(self) -> int:
        """The id the next episode will get."""
        return self._next_id

    @property
    def n_windows(self) -> int:
        return sum(t - self.t_min for t in self._lengths)

    @property
    def obs(self) -> list[np.ndarray]:
        """Each episode's observations (copies, oldest episode first)."""
        return [self._obs.rows(int(self._start[e, 0]), t + 1) for e, t in zip(self.ids, self._lengths)]

    @property
    def act(self) -> list[np.ndarray]:
        """Each episode's actions (copies, oldest episode first)."""
        return [self._act.rows(int(self._start[e, 1]), t) for e, t in zip(self.ids, self._lengths)]

    def _check_episode(self, obs: np.ndarray, act: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        obs = np.ascontiguousarray(obs, dtype=np.float32)
        act = np.ascontiguousarray(act, dtype=np.float32)
        if obs.shape[0] != act.shape[0] + 1:
            raise ValueError(f"episode: need T+1 observations for T actions, got {obs.shape[0]} and {act.shape[0]}")
        if obs.shape[0] - 1 <= self.t_min:
            raise ValueError(f"episode: {act.shape[0]} frames is too short for k={self.k}, m={self.m}")
        if not (np.all(np.isfinite(obs)) and np.all(np.isfinite(act))):
            raise ValueError("episode: contains NaN or infinite values")
        return obs, act

    def add_episode(self, obs: np.ndarray, act: np.ndarray) -> Split:
        """Add an episode, drawing its held-out windows and each member's bootstrap sample; returns that split
        (what a copy of this data set in another process needs to hold the same episode alike)."""
        obs, act = self._check_episode(obs, act)
        ts = np.arange(self.t_min, act.shape[0])
        held = self.rng.random(ts.size) < self.validation_fraction
        if self.validation_fraction and not held.any():
            held[self.rng.integers(ts.size)] = True
        val = ts[held]
        ts = ts[~held]
        boots = [self.rng.choice(ts, size=ts.size, replace=True) for _ in range(self.members)]
        split = Split(self._next_id, val, boots)
        self._insert(obs, act, split)
        return split

    def add_split(self, obs: np.ndarray, act: np.ndarray, split: Split) -> None:
        """Add an episode with the split another copy of the data set drew for it (:meth:`add_episode`)."""
        obs, act = self._check_episode(obs, act)
        if split.episode_id < self._next_id or len(split.boots) != self.members:
            raise ValueError(f"split: episode {split.episode_id} for {len(split.boots)} members does not follow "
                             f"this data set's (next id {self._next_id}, {self.members} members)")
        self._next_id = split.episode_id
        self._insert(obs, act, split)

    def _insert(self, obs: np.ndarray, act: np.ndarray, split: Split) -> None:
        eid = split.episode_id
        self._next_id = eid + 1
        if self._start.shape[0] < self._next_id:
            grown = np.full((max(2 * self._start.shape[0], self._next_id), 3), -1, dtype=np.int64)
            grown[:self._start.shape[0]] = self._start
            self._start = grown
        self._start[eid] = (self._obs.append(obs), self._act.append(act), act.shape[0])
        self.ids.append(eid)
        self._lengths.append(act.shape[0])
        self._val.append(np.asarray(split.val, dtype=np.int64))
        for e in range(self.members):
            self._boot[e].append(np.stack([np.full(split.boots[e].size, eid), split.boots[e]], axis=1))
        if self.capacity and len(self.ids) > self.capacity:
            self._evict_oldest()

    def _evict_oldest(self) -> None:
        eid, t = self.ids.pop(0), self._lengths.pop(0)
        self._val.pop(0)
        for e in range(self.members):
            self._boot[e].pop(0)
        self._obs.drop_front(t + 1)
        self._act.drop_front(t)
        self._start[eid] = -1
        held = self._start[:, 0] >= 0
        self._start[held] -= (t + 1, t, 0)

    def windows(self, pairs: np.ndarray) -> Batch:
        """Gather windows for an array of (episode_id, t) pairs, shaped (..., 2): one index gather per block."""
        pairs = np.asarray(pairs, dtype=np.int64)
        lead = pairs.shape[:-1]
        flat = pairs.reshape(-1, 2)
        eid, t = flat[:, 0], flat[:, 1]
        known = (eid >= 0) & (eid < self._start.shape[0])
        start = self._start[np.where(known, eid, 0)]
        missing = ~known | (start[:, 0] < 0)
        if missing.any():
            raise KeyError(f"episode {int(eid[missing][0])} is not in the data set")
        if ((t < self.t_min) | (t > start[:, 2] - 1)).any():
            raise ValueError(f"windows: times must be in [{self.t_min}, T-1] of their episode")
        o_rows = (start[:, 0] + t)[:, None] + np.arange(-self.k + 1, 2)  # o_{t-k+1} .. o_t, o_{t+1}
        a_rows = (start[:, 1] + t)[:, None] + np.arange(-self.m, 1)  # a_{t-m} .. a_{t-1}, a_t
        assert self._obs.data is not None and self._act.data is not None
        o = self._obs.data[torch.from_numpy(o_rows).to(self.device)]
        a = self._act.data[torch.from_numpy(a_rows).to(self.device)]
        state = torch.cat([o[:, :self.k], a[:, :self.m]], dim=1)
        shape = state.shape[2:]
        return Batch(state.reshape(*lead, self.k + self.m, *shape), a[:, self.m].reshape(*lead, *shape),
                     o[:, self.k].reshape(*lead, *shape))

    def all_pairs(self) -> np.ndarray:
        """Every (episode_id, t) that is not held out."""
        out = []
        for eid, t, val in zip(self.ids, self._lengths, self._val):
            ts = np.setdiff1d(np.arange(self.t_min, t), val)
            out.append(np.stack([np.full(ts.size, eid), ts], axis=1))
        return np.concatenate(out)

    def validation_pairs(self) -> np.ndarray:
        """The held-out (episode_id, t) of all episodes, oldest first; (0, 2) if none."""
        parts = [np.stack([np.full(v.size, eid), v], axis=1) for eid, v in zip(self.ids, self._val) if v.size]
        return np.concatenate(parts) if parts else np.zeros((0, 2), dtype=np.int64)

    def sample_members(self, batch_size: int) -> Batch:
        """One batch per member from its bootstrap sample: tensors shaped (B, E, ...)."""
        pairs = []
        for e in range(self.members):
            boot = np.concatenate(self._boot[e])
            pairs.append(boot[self.rng.integers(0, len(boot), batch_size)])
        return self.windows(np.stack(pairs, axis=1))  # (B, E, 2)

    def sample_states(self, batch_size: int) -> torch.Tensor:
        """Initial states for policy optimisation, uniformly over all windows: (B, k+m, n, n)."""
        pairs = self.all_pairs()
        return self.windows(pairs[self.rng.integers(0, len(pairs), batch_size)]).state

    def episode_arrays(self, eid: int) -> dict[str, np.ndarray]:
        """Episode ``eid``'s arrays (copies), named as in :meth:`to_arrays` without the id: ``obs``, ``act``, ``val``
        and ``boot_<member>``. What a checkpoint writes once per episode."""
        i = self.ids.index(eid)
        t = self._lengths[i]
        out = {"obs": self._obs.rows(int(self._start[eid, 0]), t + 1), "act": self._act.rows(int(self._start[eid, 1]), t),
               "val": self._val[i]}
        for e in range(self.members):
            out[f"boot_{e}"] = self._boot[e][i]
        return out

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays for saving (no pickles)."""
        out: dict[str, np.ndarray] = {"ids": np.asarray(self.ids, dtype=np.int64),
                                      "next_id": np.asarray(self._next_id)}
        for i, (eid, o, a) in enumerate(zip(self.ids, self.obs, self.act)):
            out[f"obs_{eid}"] = o
            out[f"act_{eid}"] = a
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
        if int(next_id) > (int(ids.max()) + 1 if len(ids) else 0) + 10**6:
            raise ValueError(f"next_id: {int(next_id)} is far beyond the last episode's id (an index of that size would "
                             "be allocated)")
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
        self._obs, self._act = _Frames(self.device), _Frames(self.device)
        self.ids, self._lengths, self._val, self._boot = [], [], [], [[] for _ in range(self.members)]
        self._start = np.full((int(next_id), 3), -1, dtype=np.int64)
        capacity, self.capacity = self.capacity, 0  # a saved data set is restored whole
        try:
            for i, eid in enumerate(ids.tolist()):
                boots = [boot_l[e][i][:, 1] for e in range(self.members)]
                self._insert(obs_l[i], act_l[i], Split(int(eid), val_l[i], boots))
        finally:
            self.capacity = capacity
        self._next_id = int(next_id)
