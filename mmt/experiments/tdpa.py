"""The tdpa baseline's operator-port passivity controller: predictive, force-limiting.

Why not :class:`operator_client.passivity.PassivityController` alone: its damper
``-alpha v`` acts *after* the observer has seen a deficit and is capped
(``alpha <= max_damping``, about ``2 m / T`` for a sampled damper to stay stable).
In the position-force loop over a long delay the remote force arrives while the
hand is nearly still and pushes it away slowly (measured at 2000 ms RTT: 3 N
moving the 0.1 kg sim hand 12 mm at ~15 mm/s): the capped damper then opposes
with at most ``100 N s/m x 15 mm/s = 1.5 N`` and the force keeps doing work on
the hand - 37.6 mJ generated over a 20 s trial (the observer was right; the
controller could not act on it).

:class:`PredictivePortController` keeps the same observer (the exact work of the
held force on the sampled positions, :mod:`operator_client.passivity`'s device
port convention) and changes the controller: before a force goes out it predicts
the power that force will deliver to the hand over the next tick with the
velocity estimate ``v`` and subtracts ``lambda v`` so that this power stays
within the energy the port has in store,

    (F - lambda v) . v  <=  E / T,   lambda >= 0, smallest such,

with ``lambda`` capped at ``max(F . v, 0) / |v|^2 + max_damping``: it may remove
all of the force's component along the motion (taking force away never makes a
sampled loop unstable) plus at most the classic damper's ``max_damping``. So the
force stops doing net work on the hand as soon as the store is empty, at any
speed, instead of only as fast as a capped damper allows.

Velocity: the difference over the last ``window`` samples, ``(x(n) - x(n-N)) /
(N T)``: with encoder counts of ``q`` metres its error is at most ``q / (N T)``
(38 um counts, N = 8, T = 1 ms: 4.75 mm/s, against ``q / T`` = 38 mm/s for the
backward difference), at the price of ``N T / 2`` of lag - which, measured, costs more
than the noise saves (trial.TDPA_OP_WINDOW).

Guarantee (tested, tests/test_experiment_tdpa.py): the prediction is exact when
the next tick's displacement equals ``v T``; then the observed energy after the
tick is ``>= 0`` when ``lambda`` is below its cap, and ``>= E`` (no new deficit)
when the cap binds: ``E(n+1) >= min(E(n), 0)``. Otherwise the tick's energy
differs from the prediction by ``|F_out| |dx - v T|`` (the prediction error,
which ``window = 1`` keeps smallest on exact positions).

Measured (20 s standard trials, exact hand positions; energy generated at the
device port, before -> after: the H&R damper capped at 100 N s/m -> this with 20
N s/m and ``window = 1``): 0 ms 0 -> 0 mJ, 100 ms 3.65 -> 4.75, 500 ms 14.6 -> 9.0,
1000 ms 17.9 -> 11.2, 2000 ms 37.6 -> 12.2, 5000 ms 17.2 -> 15.5 mJ (all stable
against the 20 mJ limit). With 38 um encoder counts it does not hold (see
``trial.HAND_RESOLUTION_M``).
"""

from __future__ import annotations

import numba as nb
import numpy as np

#: velocity window, samples
VELOCITY_WINDOW = 1

# the controller's state vector (one float64 array, the kernel's)
_ENERGY, _DISSIPATED, _ACTIVE, _HELD, _LAST, _HAS_LAST, _V, _COUNT = 0, 1, 2, 3, 6, 9, 10, 13
_STATE = 14


@nb.njit(cache=True, nogil=True)
def _port_step(st, hist, window, max_damping, tau, force, position, dt, out):  # pragma: no cover
    """One :meth:`PredictivePortController.step` on the state ``st (_STATE,)`` and the
    position history ``hist (window + 1, 3)`` (oldest first), the output into ``out (3,)``;
    returns the observer's energy. Scalar arithmetic in the order of the Python it replaced
    (the same numbers, tested)."""
    fx, fy, fz = force[0], force[1], force[2]
    x0, x1, x2 = position[0], position[1], position[2]
    if st[_HAS_LAST] != 0.0:
        hx, hy, hz = st[_HELD], st[_HELD + 1], st[_HELD + 2]
        l0, l1, l2 = st[_LAST], st[_LAST + 1], st[_LAST + 2]
        st[_ENERGY] -= hx * (x0 - l0) + hy * (x1 - l1) + hz * (x2 - l2)
    st[_LAST], st[_LAST + 1], st[_LAST + 2] = x0, x1, x2
    st[_HAS_LAST] = 1.0
    count = int(st[_COUNT])
    if count == window + 1:  # full: drop the oldest
        for j in range(window):
            hist[j, 0], hist[j, 1], hist[j, 2] = hist[j + 1, 0], hist[j + 1, 1], hist[j + 1, 2]
        count -= 1
    hist[count, 0], hist[count, 1], hist[count, 2] = x0, x1, x2
    count += 1
    st[_COUNT] = count
    lam = 0.0
    vx = vy = vz = 0.0
    n = count - 1
    if n >= 1 and dt > 0:
        s = 1.0 / (n * dt)
        vx, vy, vz = (x0 - hist[0, 0]) * s, (x1 - hist[0, 1]) * s, (x2 - hist[0, 2]) * s
        if tau > 0:
            a = dt / (dt + tau)
            px, py, pz = st[_V], st[_V + 1], st[_V + 2]
            vx, vy, vz = px + a * (vx - px), py + a * (vy - py), pz + a * (vz - pz)
            st[_V], st[_V + 1], st[_V + 2] = vx, vy, vz
        v2 = vx * vx + vy * vy + vz * vz
        if v2 > 1e-18:
            p = fx * vx + fy * vy + fz * vz  # power the force would deliver to the hand
            budget = st[_ENERGY] / dt
            if p > budget:
                lam = min((p - budget) / v2, max(p, 0.0) / v2 + max_damping)
    if lam > 0.0:
        fx -= lam * vx
        fy -= lam * vy
        fz -= lam * vz
        st[_DISSIPATED] += lam * (vx * vx + vy * vy + vz * vz) * dt
        st[_ACTIVE] += 1.0
    st[_HELD], st[_HELD + 1], st[_HELD + 2] = fx, fy, fz
    out[0], out[1], out[2] = fx, fy, fz
    return st[_ENERGY]


class PredictivePortController:
    """Observer + predictive force-limiting controller at a device port (3 axes).

    ``step(force, position, dt) -> force to send``: ``force`` is what the renderer
    wants to apply to the device (N), ``position`` the device's sampled position (m).
    ``energy`` (J) is the observer: ``-sum F_held . dx``, the energy the hand put in;
    ``dissipated`` (J) sums the predicted work the correction removed. One compiled
    call a tick (:func:`_port_step`); :meth:`step_into` skips the copies.
    """

    def __init__(self, max_damping: float, window: int = VELOCITY_WINDOW, tau: float = 0.0) -> None:
        self.tau = float(tau)
        if not (max_damping >= 0 and window >= 1):
            raise ValueError("max_damping: must be >= 0; window: must be >= 1")
        self.max_damping = float(max_damping)
        self.window = int(window)
        self._state = np.zeros(_STATE)
        self.energy = 0.0  # the observer (the state's, returned by every step)
        self._hist = np.zeros((self.window + 1, 3))
        self._out = np.zeros(3)
        self._force = np.zeros(3)
        self._position = np.zeros(3)

    @property
    def dissipated(self) -> float:
        return float(self._state[_DISSIPATED])

    @property
    def active_ticks(self) -> int:
        return int(self._state[_ACTIVE])

    def step_into(self, force: np.ndarray, position: np.ndarray, dt: float) -> np.ndarray:
        """:meth:`step` for float64 ``(3,)`` arrays without copies: returns the controller's
        own output array, which the next call overwrites (the trial's per-tick path)."""
        self.energy = _port_step(
            self._state, self._hist, self.window, self.max_damping, self.tau, force, position,
            float(dt), self._out,
        )  # fmt: skip
        return self._out

    def step(self, force: np.ndarray, position: np.ndarray, dt: float) -> np.ndarray:
        f, x = self._force, self._position
        f[:] = force
        x[:] = position
        return self.step_into(f, x, dt).copy()
