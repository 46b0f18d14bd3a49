"""The optimised modal integrator (Gendron & Lena 1994): ``v_t = v_{t-1} + K diag(g) K^T G o_t``.

The gains are set per group of KL modes (by radial order, :func:`~po4ao.control.modal.radial_orders`). They are
optimised on a recorded closed loop (:func:`replay_residual_power`): the pseudo-open-loop coefficients of the
record are fed, mode by mode, through an integrator loop with the same delay at each candidate gain, and each
group takes the gain of least residual power (with the sensor noise in the record, so the noise propagation is
in the trade-off). The tuning on the bench is :func:`po4ao.tuning.tune_modal_integrator`.
"""

from __future__ import annotations

import numpy as np

from po4ao.control.modal import CommandTrack, ModalBasis, radial_orders


def mode_groups(n_modes: int, orders_per_group: int) -> np.ndarray:
    """Group index of each mode: ``orders_per_group`` radial orders to a group, from tip-tilt up."""
    return (radial_orders(n_modes) - 1) // int(orders_per_group)


class ModalIntegrator:
    """An integrator with one gain per controlled KL mode.

    ``gains``: (n_modes,) per-mode gains. With every gain equal to g it is the integrator of gain g on a
    modal reconstructor (whose observations lie in the span of the controlled modes)."""

    def __init__(self, basis: ModalBasis, gains: np.ndarray, groups: np.ndarray | None = None) -> None:
        gains = np.asarray(gains, dtype=np.float64)
        if gains.shape != (basis.n_modes,):
            raise ValueError(f"gains: expected {basis.n_modes} values, got shape {gains.shape}")
        if not np.all((gains > 0) & (gains <= 2)):
            raise ValueError("gains: every gain must be in (0, 2]")
        self.basis, self.gains = basis, gains
        self.groups = groups
        self.name = "modal-integrator"

    def reset(self) -> None:
        pass

    def observe(self, obs: np.ndarray, action: np.ndarray) -> None:
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.basis.image(self.gains * self.basis.coefficients(obs))

    def describe(self) -> dict:
        """Gains by group, for summaries."""
        if self.groups is None:
            return {"gains": self.gains.tolist()}
        return {"group_of_mode": self.groups.tolist(),
                "group_gains": [float(self.gains[self.groups == k][0]) for k in range(int(self.groups.max()) + 1)]}


def replay_residual_power(pol: np.ndarray, gains: np.ndarray, delay: int, leak: float = 1.0,
                          skip: int | None = None) -> np.ndarray:
    """Mean measured residual power of each mode under each integrator gain, replayed on a POL record.

    Parameters
    ----------
    pol : (T, n_modes) pseudo-open-loop coefficients (nm), noise included.
    gains : (G,) candidate gains.
    delay : frames from a measurement to the first frame its command acts on (the environment's).
    skip : frames discarded as the closing transient (default T // 3).

    Returns
    -------
    (G, n_modes) mean of ``m_t^2`` with ``m_t = p_t - u_{t-d+1}`` and ``u_{t+1} = leak u_t + g m_t``: the
    linear-sensor model of the loop the record came from, at every gain at once.
    """
    pol = np.asarray(pol, dtype=np.float64)
    g = np.asarray(gains, dtype=np.float64)[:, None]
    T, n = pol.shape
    skip = T // 3 if skip is None else skip
    track = CommandTrack(delay, leak, (g.shape[0], n))  # one loop per candidate gain
    total = np.zeros((g.shape[0], n))
    for t in range(T):
        m = pol[t] - track.applied
        if t >= skip:
            total += m * m
        track.push(g * m)
    return total / max(T - skip, 1)


def optimal_group_gains(pol: np.ndarray, groups: np.ndarray, candidates: tuple[float, ...], delay: int,
                        leak: float = 1.0) -> np.ndarray:
    """Per-mode gains: each group's candidate of least summed replayed residual power."""
    power = replay_residual_power(pol, np.asarray(candidates), delay, leak)
    gains = np.empty(pol.shape[1])
    for k in np.unique(groups):
        members = groups == k
        gains[members] = candidates[int(np.argmin(power[:, members].sum(axis=1)))]
    return gains
