"""Time-domain passivity observer (PO) and controller (PC), Hannaford & Ryu 2002.

A one-port is *passive* when the energy that has flowed into it is never
negative: ``E(n) = sum_k f(k) . v(k) dt >= 0`` with ``f`` the force applied
*into* the port and ``v`` its velocity (both 3-vectors or scalars, SI). The
**observer** sums that energy online; the **controller** adds, in any tick
where the sum has gone negative, a variable damper

    alpha = -E / (v . v  dt)        (N s/m, only while E < 0)

on the port's output force, which dissipates exactly the deficit in that tick
(``alpha v.v dt = -E``), so the observed energy is brought back to zero
(Hannaford & Ryu, IEEE T-RA 18(1), 2002, eqs. 8-11). ``alpha`` is capped at
``max_damping`` (a damper larger than about ``2 m / T`` would itself be
unstable in sampled time); an uncancelled deficit is carried over.

Guarantees (checked by tests/test_passivity.py):

* :class:`PassivityPort` (force and velocity of the same tick, H&R's form):
  with ``max_damping = inf`` the observed energy after every tick in which the
  port moves is ``>= 0`` up to float rounding (``1e-12 |E|``); with a cap, the
  deficit left is ``min(0, E + max_damping v.v dt)``.
* :class:`PassivityController` (device port): the observed energy is the
  exact work of the held force on the sampled positions; a deficit seen at
  tick n is removed by the damper during interval n -> n+1 up to the error of
  predicting that interval's displacement with the filtered velocity, so the
  energy stays above ``-(one tick's deficit + that error)``; tested on a
  sampled 2000 N/m wall with quantised positions (net energy >= -1 mJ, against
  the tens of mJ the same wall generates without the controller).

**Device port** (:class:`PassivityController`, impedance causality: position
in, force out). A real device gives encoder positions, not velocities. The
force a tick commands is held (zero-order hold) until the next tick, so the
energy the renderer put into the hand over that interval is exactly
``F(n-1) . (x(n) - x(n-1))``: the observer uses the *held* force and the raw
backward-difference velocity (then ``f . v dt`` is that product exactly), and
the damper uses a first-order-filtered backward difference (time constant
``velocity_tau``; quantised positions make the raw difference a train of
spikes). Sign convention there: ``force`` is what the renderer applies *to the
device*, so the power *into* the renderer is ``-force . v``.

Public API (stable; the ``experiments`` branch builds a bilateral TDPA on it):

* :func:`observe_energy` ``(energy, force, velocity, dt) -> energy`` - scalar port.
* :func:`observe_energy3` ``(energy, f0, f1, f2, v0, v1, v2, dt) -> energy`` - 3-vector port.
* :func:`pc_damping` ``(energy, v_squared, dt, max_damping) -> alpha`` (>= 0).
* :func:`filtered_velocity` ``(v_prev, x_prev, x, dt, tau) -> v`` - one axis.
* :class:`PassivityPort` - observer + controller for a port whose force and
  velocity you already have (``step(force_in, velocity, dt) -> corrected
  force_in``; scalars or (3,) arrays).
* :class:`PassivityController` - the device port: ``step(force, position, dt)
  -> force to send``, velocity estimated from positions; ``energy``,
  ``dissipated`` (J), ``alpha`` (N s/m of the last tick), ``active_ticks``.

The scalar kernels are ``numba.njit`` functions, callable from Python and from
other compiled kernels.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

#: Default cap of the controller's damper, N s/m. The Falcon is specified for
#: 20 N s/m of rendered damping (CHAI3D); well below 2 m / T for a 0.1 kg hand at 1 kHz.
MAX_DAMPING = 20.0
#: Default time constant of the velocity filter, s (2 ms: 80 Hz corner at 1 kHz).
VELOCITY_TAU = 0.002


@nb.njit(cache=True, nogil=True)
def observe_energy(energy: float, force: float, velocity: float, dt: float) -> float:
    """Observer step of a scalar port: ``energy + force * velocity * dt`` (J).

    ``force`` is the force applied into the port (N), ``velocity`` its velocity (m/s).
    """
    return energy + force * velocity * dt


@nb.njit(cache=True, nogil=True)
def observe_energy3(
    energy: float, f0: float, f1: float, f2: float, v0: float, v1: float, v2: float, dt: float
) -> float:
    """Observer step of a 3-vector port: ``energy + (f . v) dt`` (J)."""
    return energy + (f0 * v0 + f1 * v1 + f2 * v2) * dt


@nb.njit(cache=True, nogil=True)
def pc_damping(energy: float, v_squared: float, dt: float, max_damping: float) -> float:
    """Controller damper (N s/m): ``-energy / (v_squared dt)`` while ``energy < 0``, else 0,
    capped at ``max_damping``; 0 when the port does not move (``v_squared`` ~ 0)."""
    if energy >= 0.0 or dt <= 0.0 or v_squared <= 1e-30:
        return 0.0
    alpha = -energy / (v_squared * dt)
    if alpha > max_damping:
        return max_damping
    return alpha


@nb.njit(cache=True, nogil=True)
def filtered_velocity(v_prev: float, x_prev: float, x: float, dt: float, tau: float) -> float:
    """Backward difference ``(x - x_prev) / dt`` through a first-order low-pass (tau, s):
    ``v = v_prev + dt / (dt + tau) * ((x - x_prev) / dt - v_prev)``; ``tau = 0`` gives the
    raw difference."""
    if dt <= 0.0:
        return v_prev
    a = dt / (dt + tau)
    return v_prev + a * ((x - x_prev) / dt - v_prev)


# device-port state vector (PassivityController.state)
S_ENERGY = 0
S_DISSIPATED = 1
S_ALPHA = 2
S_ACTIVE = 3
S_HAS_POSITION = 4
S_VELOCITY = 5  # 3
S_LAST_POSITION = 8  # 3
S_LAST_FORCE = 11  # 3
S_WIDTH = 14


@nb.njit(cache=True, nogil=True)
def device_port_step(
    state, force, position, dt, max_damping, tau, enabled, bound, out
):  # pragma: no cover - compiled
    """One tick of :class:`PassivityController` on ``state (S_WIDTH,)``, ``dim = len(force)``:
    writes the force to send into ``out``. A non-finite position or ``dt <= 0`` passes the
    force through unobserved."""
    dim = force.shape[0]
    for j in range(dim):
        out[j] = force[j]
    state[S_ALPHA] = 0.0
    ok = math.isfinite(dt) and dt > 0.0
    for j in range(dim):
        ok = ok and math.isfinite(position[j])
    if not ok:
        for j in range(dim):
            state[S_LAST_FORCE + j] = out[j]
        return
    e = state[S_ENERGY]
    v2 = 0.0
    if state[S_HAS_POSITION] != 0.0:
        for j in range(dim):
            x_prev = state[S_LAST_POSITION + j]
            e -= state[S_LAST_FORCE + j] * (position[j] - x_prev)  # held force x displacement
            v = filtered_velocity(state[S_VELOCITY + j], x_prev, position[j], dt, tau)
            state[S_VELOCITY + j] = v
            v2 += v * v
    for j in range(dim):
        state[S_LAST_POSITION + j] = position[j]
    state[S_HAS_POSITION] = 1.0
    alpha = 0.0
    if enabled and e < 0.0:
        if bound:
            fm = 0.0
            for j in range(dim):
                fm += force[j] * force[j]
            fm = math.sqrt(fm)
            if fm > 0.0:
                vn = 0.0
                for j in range(dim):
                    vn += state[S_VELOCITY + j] * force[j] / fm  # > 0: moving along the force
                if vn > 0.0:
                    alpha = pc_damping(e, vn * vn, dt, max_damping)
                    cut = min(alpha * vn, fm)  # only take force away, at most all of it
                    if cut > 0.0:
                        for j in range(dim):
                            out[j] -= cut * force[j] / fm
                        state[S_DISSIPATED] += cut * vn * dt
                        state[S_ACTIVE] += 1.0
                    else:
                        alpha = 0.0
        else:
            alpha = pc_damping(e, v2, dt, max_damping)
            if alpha > 0.0:
                for j in range(dim):
                    out[j] -= alpha * state[S_VELOCITY + j]
                state[S_DISSIPATED] += alpha * v2 * dt
                state[S_ACTIVE] += 1.0
    # the damper's work is not credited to the energy: the next observation measures it
    state[S_ENERGY] = e
    state[S_ALPHA] = alpha
    for j in range(dim):
        state[S_LAST_FORCE + j] = out[j]


def _vec(value: float | np.ndarray) -> np.ndarray:
    return np.atleast_1d(np.asarray(value, dtype=np.float64))


class PassivityPort:
    """Observer + controller on a port whose force and velocity are known.

    ``step(force_in, velocity, dt)`` with ``force_in`` the force applied *into*
    the port (scalar or (3,)) returns the corrected force ``force_in + alpha v``:
    the damper makes the port absorb the deficit. The observed energy includes
    the damper's work, so ``energy >= 0`` after every tick unless ``alpha``
    hit ``max_damping`` or the port did not move.
    """

    def __init__(self, max_damping: float = math.inf, enabled: bool = True) -> None:
        if not (max_damping > 0):
            raise ValueError(f"max_damping: must be > 0 N s/m, got {max_damping!r}")
        self.max_damping = float(max_damping)
        self.enabled = bool(enabled)
        self.energy = 0.0
        self.dissipated = 0.0
        self.alpha = 0.0
        self.active_ticks = 0

    def reset(self) -> None:
        self.energy = self.dissipated = self.alpha = 0.0
        self.active_ticks = 0

    def step(self, force_in: float | np.ndarray, velocity: float | np.ndarray, dt: float):
        f = _vec(force_in)
        v = _vec(velocity)
        e = self.energy + float(f @ v) * dt
        alpha = pc_damping(e, float(v @ v), dt, self.max_damping) if self.enabled else 0.0
        if alpha > 0.0:
            work = alpha * float(v @ v) * dt
            e += work
            self.dissipated += work
            self.active_ticks += 1
            f = f + alpha * v
        self.energy, self.alpha = e, alpha
        return float(f[0]) if np.ndim(force_in) == 0 else f


class PassivityController:
    """Passivity observer + controller at the device port (position in, force out).

    Parameters
    ----------
    dim : 1 or 3, the port's dimension
    max_damping : cap of the damper, N s/m (:data:`MAX_DAMPING`)
    velocity_tau : time constant of the damper's velocity filter, s
    enabled : False keeps observing (``energy`` is still reported) but never damps
    bound_to_force : True (the loop's default): the damper acts only along the
        commanded force and only takes force away - never a force in free space,
        never a harder push, never a pull; ``alpha`` then uses the velocity along
        the force. False: the plain H&R damper on the whole velocity.

    ``step(force, position, dt) -> force_out`` (N; scalars or (dim,) arrays):
    ``force`` is what the renderer wants to apply *to the device* this tick,
    ``position`` the device's (possibly quantised) position sample, m. The
    energy of the previous interval is ``-F_sent(n-1) . (x(n) - x(n-1))``
    (held force times displacement; >= 0 means the renderer absorbed energy);
    when the total is negative, ``force_out = force - alpha v_f`` with
    ``alpha = pc_damping(E, |v_f|^2, dt, max_damping)`` (with ``bound_to_force``:
    ``v_f`` is its component along the force, and the cut is clipped to
    ``[0, |force|]``); its expected work
    ``alpha |v_f|^2 dt`` is added to ``dissipated`` (J) but not to ``energy``:
    the next tick's observation measures what the corrected force really did,
    so a misprediction (filter lag, quantisation) is corrected next tick, never
    accumulated.
    """

    def __init__(
        self,
        dim: int = 3,
        max_damping: float = MAX_DAMPING,
        velocity_tau: float = VELOCITY_TAU,
        enabled: bool = True,
        bound_to_force: bool = True,
    ) -> None:
        if dim not in (1, 3):
            raise ValueError(f"dim: must be 1 or 3, got {dim!r}")
        if not (max_damping > 0):
            raise ValueError(f"max_damping: must be > 0 N s/m, got {max_damping!r}")
        if not (math.isfinite(velocity_tau) and velocity_tau >= 0):
            raise ValueError(f"velocity_tau: must be >= 0 s, got {velocity_tau!r}")
        self.dim = dim
        self.max_damping = float(max_damping)
        self.velocity_tau = float(velocity_tau)
        self.enabled = bool(enabled)
        self.bound_to_force = bool(bound_to_force)
        self.state = np.zeros(S_WIDTH)
        self._force = np.zeros(self.dim)
        self._position = np.zeros(self.dim)
        self._out = np.zeros(self.dim)

    def reset(self) -> None:
        """Forget the history (energy, velocity, last force). In place: the haptic loop's
        compiled tick holds these arrays' addresses, so they are never replaced."""
        for array in (self.state, self._force, self._position, self._out):
            array[:] = 0.0

    @property
    def energy(self) -> float:
        """Observed energy so far, J (>= 0: the renderer absorbed at least what it gave)."""
        return float(self.state[S_ENERGY])

    @property
    def dissipated(self) -> float:
        """Energy the controller's damper took out so far, J."""
        return float(self.state[S_DISSIPATED])

    @property
    def alpha(self) -> float:
        """The damper of the last tick, N s/m (0: it did not act)."""
        return float(self.state[S_ALPHA])

    @property
    def active_ticks(self) -> int:
        return int(self.state[S_ACTIVE])

    @property
    def velocity(self) -> np.ndarray:
        """(dim,) the filtered velocity estimate, m/s (a copy)."""
        return self.state[S_VELOCITY : S_VELOCITY + self.dim].copy()

    def sent(self, force: float | np.ndarray) -> None:
        """Tell the observer what was finally sent (after clamps downstream), if it
        differs from what :meth:`step` returned; the energy uses the held force."""
        f = np.atleast_1d(np.asarray(force, dtype=np.float64))
        self.state[S_LAST_FORCE : S_LAST_FORCE + self.dim] = f

    def step_into(self, force: np.ndarray, position: np.ndarray, dt: float) -> np.ndarray:
        """:meth:`step` for ``(dim,)`` float64 arrays, without copies: returns the
        controller's own output array, which the next call overwrites (the haptic loop's
        per-tick path; same numbers as :meth:`step`)."""
        device_port_step(
            self.state,
            force,
            position,
            dt,
            self.max_damping,
            self.velocity_tau,
            self.enabled,
            self.bound_to_force,
            self._out,
        )
        return self._out

    def step(self, force: float | np.ndarray, position: float | np.ndarray, dt: float):
        scalar = np.ndim(force) == 0
        f, x = self._force, self._position
        try:
            f[:] = force
            x[:] = position
        except ValueError:
            raise ValueError(f"force, position: must have {self.dim} components") from None
        device_port_step(
            self.state,
            f,
            x,
            float(dt),
            self.max_damping,
            self.velocity_tau,
            self.enabled,
            self.bound_to_force,
            self._out,
        )
        return float(self._out[0]) if scalar else self._out.copy()
