"""Model updates without force jumps: pose interpolation, force-continuous mesh and material swaps.

New meshes, poses and materials arrive while the user may be touching the
object. Replacing a parameter naively makes the force jump (Song, Ding,
Shang, Liang, "Model-mediated teleoperation with improved stability",
IJARS 2018): with penetration ``d`` a stiffness step ``dk`` changes the force
by ``dk * d`` at once, and a surface moved by ``dx`` by ``k * dx``. The rules:

* **Not in contact** (and the update would not put the object onto the
  proxy): applied at once.
* **Pose of a touched object**: interpolated (translation lerp, rotation
  slerp) so the surface point under the proxy moves at most
  ``pose_share * allowance / stiffness`` per tick; the proxy is pushed by
  the moving surface, so the force changes by at most ``pose_share * allowance``.
* **Mesh or material of a touched object**: swapped at once (the proxy is
  pushed out of a new mesh if needed, so it is never left inside), and the
  force step that causes is absorbed into an *offset*: the tick is rendered
  with the old and the new model, ``offset += F_old - F_new``, and the offset
  is then reduced by at most ``decay_share * allowance`` per tick. The offset
  acts only while the hand presses (it is dropped at lift-off: no contact and
  the device no longer behind the last contact plane, so free space is
  force-free; a removed mesh still lets its force go gradually) and never
  turns the contact force into a pull (the output's component against the
  contact normal is removed).

``allowance = max(fraction * |F|, floor)`` with the last output force, i.e.
10 % of the current force or 0.1 N (about the force JND of 7-10 %). With the
device held still, every update-induced step is therefore at most
``(pose_share + decay_share) * allowance < allowance``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numba as nb
import numpy as np

from operator_client.proxy import (
    IO_ACTIVE,
    IO_FORCE,
    IO_NORMAL,
    IO_PROXY,
    ProxyRenderer,
    check_step_inputs,
    proxy_step,
)
from operator_client.world import F_PRESENT, F_STIFFNESS, Material, ObjectGeometry, Pose, World


@dataclass(frozen=True)
class BlendConfig:
    fraction: float = 0.10  # of the current force
    floor: float = 0.10  # N
    pose_share: float = 0.4  # of the allowance, spent on moving a touched object
    decay_share: float = 0.5  # of the allowance, spent on removing the offset
    contact_margin: float = 2e-4  # m: an update closer than this to the proxy counts as touching

    def __post_init__(self) -> None:
        if not (0 < self.fraction and 0 < self.floor):
            raise ValueError("fraction and floor: must be > 0")
        if not (
            0 < self.pose_share and 0 < self.decay_share and self.pose_share + self.decay_share < 1
        ):
            raise ValueError("pose_share, decay_share: must be > 0 with a sum below 1")

    def allowance(self, force_magnitude: float) -> float:
        """Largest force step (N) an update may cause this tick."""
        return max(self.fraction * force_magnitude, self.floor)


@nb.njit(cache=True, nogil=True)
def render_quiet(
    goal,
    velocity,
    use_velocity,
    dt,
    io,
    table,
    frames,
    params,
    mask,
    gather_cache,
    gather_table,
    output,
    contact_normal,
    contact_proxy,
):  # pragma: no cover - compiled
    """A :meth:`ModelUpdater.step_checked` tick with nothing pending and no offset
    (:attr:`ModelUpdater.quiet`), compiled: the renderer's tick (:func:`proxy_step` on the
    renderer's arrays, ``goal (3,)`` m), the last contact's normal and proxy ``(3,)`` kept
    while in contact, the force into ``output (3,)`` N. Used by the updater itself and
    inside the haptic loop's nominal kernel: one place for this bookkeeping."""
    proxy_step(
        goal,
        velocity,
        use_velocity,
        dt,
        io,
        table,
        frames,
        params,
        mask,
        gather_cache,
        gather_table,
    )
    if io[IO_ACTIVE] > 0:
        for j in range(3):
            contact_normal[j] = io[IO_NORMAL + j]
            contact_proxy[j] = io[IO_PROXY + j]
    for j in range(3):
        output[j] = io[IO_FORCE + j]


class ModelUpdater:
    """Runs the renderer each tick and applies pending updates to the world.

    ``step(goal, dt) -> force`` replaces ``renderer.step`` in the haptic loop.
    ``on_release(k, geometry)`` is called with every geometry taken out of the
    world (the loop frees its shared memory).
    """

    def __init__(
        self,
        renderer: ProxyRenderer,
        config: BlendConfig | None = None,
        on_release: Callable[[int, ObjectGeometry], None] | None = None,
    ) -> None:
        self.renderer = renderer
        self.world: World = renderer.world
        self.config = config or BlendConfig()
        self.on_release = on_release
        self.offset = np.zeros(3)
        self._offset_active = False
        self._contact_normal = np.zeros(3)  # of the last tick in contact
        self._contact_proxy = np.zeros(3)
        self.output = np.zeros(3)
        self._pose_targets: dict[int, Pose] = {}
        self._geometry: dict[int, ObjectGeometry | None] = {}
        self._material: dict[int, Material] = {}
        self.applied_instantly = 0
        self.blended = 0

    # -- requests (from the command stream) ------------------------------------
    def request_pose(self, k: int, pose: Pose) -> None:
        self._pose_targets[k] = pose

    def request_geometry(self, k: int, geometry: ObjectGeometry | None) -> None:
        """Replace object ``k``'s mesh (None removes it: the mesh is then missing)."""
        previous = self._geometry.pop(k, None)
        if previous is not None and self.on_release is not None:
            self.on_release(k, previous)  # superseded before it was ever used
        self._geometry[k] = geometry

    def request_material(self, k: int, material: Material) -> None:
        """Replace object ``k``'s material (stiffness, damping, friction, shading)."""
        self._material[k] = material

    @property
    def quiet(self) -> bool:
        """Nothing pending, no offset, the renderer initialised: a tick is the renderer's
        alone (:func:`render_quiet`)."""
        return self.renderer.initialized and not (
            self._offset_active or self._pose_targets or self._geometry or self._material
        )

    @property
    def pending(self) -> bool:
        return bool(self._pose_targets or self._geometry or self._material)

    def blending(self, k: int) -> bool:
        return k in self._pose_targets

    # -- the tick --------------------------------------------------------------
    def _touching(
        self, k: int, pose: Pose | None = None, geometry: ObjectGeometry | None = None
    ) -> bool:
        """Object ``k`` is in contact, or would be with the given pose / geometry."""
        r = self.renderer
        if not r.initialized:
            return False
        if r.touching(k):
            return True
        world = self.world
        saved_frame = world.frames[k].copy()
        saved_row = world.table[k].copy()
        try:  # evaluate the candidate in place, then put the tables back
            if pose is not None:
                world.write_pose_row(k, pose)
            if geometry is not None:
                world.table[k] = geometry.row
                world.frames[k, F_PRESENT] = 1.0
            if world.frames[k, F_PRESENT] == 0.0:
                return False
            clearance = r.clearances()[k]
        finally:
            world.frames[k] = saved_frame
            world.table[k] = saved_row
        return clearance < self.config.contact_margin

    def step(self, goal: np.ndarray, dt: float, velocity: np.ndarray | None = None) -> np.ndarray:
        """One tick with updates applied; returns the force (N), a view reused next tick."""
        goal, dt, velocity = check_step_inputs(goal, dt, velocity)
        return self.step_checked(goal, dt, velocity)

    def step_checked(
        self, goal: np.ndarray, dt: float, velocity: np.ndarray | None = None
    ) -> np.ndarray:
        """:meth:`step` for inputs :func:`check_step_inputs` already returned (or that the
        caller checked: ``goal`` a finite float64 ``(3,)``, ``dt > 0``): the haptic loop's
        per-tick path. With nothing pending and no offset it is the renderer's tick alone."""
        r = self.renderer
        if self.quiet:
            use = velocity is not None
            render_quiet(
                goal,
                velocity if use else r._no_velocity,
                use,
                dt,
                r.io,
                r.world.table,
                r.world.frames,
                r.params,
                r.mask,
                r.gather_cache,
                r.gather_table,
                self.output,
                self._contact_normal,
                self._contact_proxy,
            )
            return self.output
        cfg = self.config
        if not r.initialized:
            r.reset(goal)
        o = self.output
        allowance = cfg.allowance(math.sqrt(o[0] * o[0] + o[1] * o[1] + o[2] * o[2]))
        if self._pose_targets:
            self._step_poses(allowance)
        raw = None
        if self._geometry or self._material:
            raw = self._swap_models(goal, dt, velocity)
        if raw is None:
            raw = r.step_unchecked(goal, dt, velocity)
        # let the offset go, at most decay_share * allowance per tick; it exists only to
        # smooth a contact force, so it goes at once when the hand lifts off (no contact,
        # the device no longer behind the last contact plane). A contact that ended
        # because its mesh was removed keeps it: that force goes gradually.
        if r.in_contact:
            self._contact_normal[:] = r.io[IO_NORMAL : IO_NORMAL + 3]
            self._contact_proxy[:] = r.io[IO_PROXY : IO_PROXY + 3]
        elif (
            self._offset_active
            and float((goal - self._contact_proxy) @ self._contact_normal) >= -r.radius
        ):
            self.offset[:] = 0.0
            self._offset_active = False
        if self._offset_active:
            m = self.offset_magnitude
            keep = max(0.0, m - cfg.decay_share * allowance)
            if keep == 0.0:
                self.offset[:] = 0.0
                self._offset_active = False
            else:
                self.offset *= keep / m
            out = self.output
            np.add(raw, self.offset, out=out)
            # ... and never makes the contact pull: no component into the surface
            n = self._contact_normal
            push = float(out[0] * n[0] + out[1] * n[1] + out[2] * n[2])
            if push < 0.0:
                out -= push * n
        else:
            self.output[:] = raw
        return self.output

    def _step_poses(self, allowance: float) -> None:
        proxy = self.renderer.proxy
        for k in list(self._pose_targets):
            target = self._pose_targets[k]
            current = self.world.objects[k].pose
            if not self._touching(k) and not self._touching(k, pose=target):
                self.world.set_pose(k, target)
                del self._pose_targets[k]
                self.applied_instantly += 1
                continue
            stiffness = max(float(self.world.frames[k, F_STIFFNESS]), 1e-9)
            max_move = self.config.pose_share * allowance / stiffness
            # the point under the proxy moves about as far as the proxy centre would
            # (rotation: lever arm within r of it; 10 % margin covers that)
            move = current.displacement(target, proxy) * 1.1
            if move <= max_move:
                self.world.set_pose(k, target)
                del self._pose_targets[k]
            else:
                self.world.set_pose(k, current.interpolate(target, max_move / move))
            self.blended += 1
        # a touched object moves by less than a tick's allowance: the proxy's
        # next gather sees the (shallow) overlap and is pushed out along the surface

    def _swap_models(
        self, goal: np.ndarray, dt: float, velocity: np.ndarray | None
    ) -> np.ndarray | None:
        """Apply pending meshes and materials; returns this tick's raw force if it was
        rendered here."""
        r = self.renderer
        touching: dict[tuple[str, int], bool] = {}
        for k, g in self._geometry.items():
            if g is None:  # removing a touched mesh: the force goes, smoothly
                touching[("geometry", k)] = r.touching(k)
            else:
                touching[("geometry", k)] = self._touching(k) or self._touching(k, geometry=g)
        for k in self._material:
            touching[("material", k)] = self._touching(k)
        raw = None
        if any(touching.values()):
            snap = r.snapshot()
            before = r.step_unchecked(goal, dt, velocity).copy()
            r.restore(snap)
        for k, g in self._geometry.items():
            old = self.world.set_geometry(k, g)
            if old is not None and self.on_release is not None:
                self.on_release(k, old)
        for k, m in self._material.items():
            self.world.set_material(k, m)
        for t in touching.values():
            if t:
                self.blended += 1
            else:
                self.applied_instantly += 1
        if self._geometry:
            r.depenetrate()
        self._geometry.clear()
        self._material.clear()
        if any(touching.values()):
            raw = r.step_unchecked(goal, dt, velocity)
            self.offset += before - raw
            if not np.all(np.isfinite(self.offset)):
                self.offset[:] = 0.0
            self._offset_active = self.offset_magnitude > 0.0
        return raw

    @property
    def offset_magnitude(self) -> float:
        o = self.offset
        return math.sqrt(o[0] * o[0] + o[1] * o[1] + o[2] * o[2])
