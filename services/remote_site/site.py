"""The remote site's simulation core: truth, perception, robot, estimation, published model.

A plain object with no clock, no sockets and no threads: it advances only in
:meth:`RemoteSite.step`, and with the same scene, seed and sequence of
:meth:`RemoteSite.command` / ``step`` calls it produces the same results, bit
for bit. The ZeroMQ server (:mod:`services.remote_site.server`) runs it in
real time; a link emulator or an experiment can run it in virtual time.

Per control tick (``config.tick_s``, 1 ms by default; ``step(dt)`` runs as
many ticks as ``dt`` holds and carries the remainder over):

1. objects whose ``discovery_s`` has come are *discovered*: an
   ``object_upsert`` is queued (revision 1);
2. the robot moves towards the last command and touches the true objects
   (:mod:`.robot`, sub-stepped if a stiff material needs it), free objects
   move (:mod:`.world`), perception tracks them;
3. each contact reading is associated with the discovered object whose
   estimated surface is nearest (within ``association_m``) and fed to its
   estimator (:mod:`.estimation`);
4. every ``fit_interval_s`` the estimators refit and the correction policy
   queues ``model_correction`` messages (deadband / settled / tracking).

Every queued model update gets the next model sequence number at once, so
``snapshot()`` and the updates always agree (the Clone pattern's invariant:
applying updates with seq > snapshot seq to the snapshot gives the current model).

Units: site frame SI inside; :class:`protocol.remote.ObjectState` (model
units, scene frame) at the edge, converted through the scene's workspace mapping.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from protocol.remote import ModelCorrection, ObjectRemove, ObjectState, ObjectUpsert
from protocol.scene import MaterialModel, PoseModel, SceneModel
from protocol.site_scene import DynamicsModel, PerceptionModel
from protocol.surface import SurfaceModel
from protocol.units import WorkspaceMapping
from services.remote_site.contact import ROW, ContactMesh, PackedMeshes
from services.remote_site.estimation import (
    PLACED_COLUMNS,
    CorrectionPolicy,
    EstimatorConfig,
    ObjectEstimator,
    Published,
    nearest_estimate,
    placement_row,
    surface_shift,
    warm_kernels,
)
from services.remote_site.frames import Similarity
from services.remote_site.perception import Belief, perceive, shape_correlation
from services.remote_site.robot import ContactReading, Robot, RobotConfig
from services.remote_site.world import Environment, TrueObject
from tessellator.api import tessellate
from tessellator.scene import scene_surfaces
from tessellator.surface import NurbsSurface


@dataclass(frozen=True)
class SiteConfig:
    """Settings of the simulation core."""

    tick_s: float = 0.001
    truth_eps_factor: float = 0.1  # contact meshes at this fraction of each object's eps
    robot: RobotConfig = field(default_factory=RobotConfig)
    estimation: EstimatorConfig = field(default_factory=EstimatorConfig)

    def __post_init__(self) -> None:
        if not (0 < self.tick_s <= 0.01):
            raise ValueError(f"tick_s: must be in (0, 0.01] s, got {self.tick_s!r}")
        if not (0 < self.truth_eps_factor <= 1):
            raise ValueError("truth_eps_factor: must be in (0, 1]")


@dataclass(frozen=True)
class ObjectSpec:
    """One object of the remote environment, before it is built (scene units)."""

    name: str
    surfaces: list[NurbsSurface]
    pose: PoseModel
    scale: float
    eps: float
    material: MaterialModel
    dynamics: DynamicsModel = field(default_factory=DynamicsModel)
    perception: PerceptionModel = field(default_factory=PerceptionModel)


@dataclass(frozen=True)
class ModelUpdate:
    """A queued model-topic message: its model ``seq``, type and fields (no envelope yet)."""

    seq: int
    kind: str  # "object_upsert", "object_remove" or "model_correction"
    fields: dict[str, Any]

    def to_message(self, sender: str, sent: float) -> ObjectUpsert | ObjectRemove | ModelCorrection:
        cls = {
            "object_upsert": ObjectUpsert,
            "object_remove": ObjectRemove,
            "model_correction": ModelCorrection,
        }[self.kind]
        return cls(sender=sender, seq=self.seq, sent=sent, **self.fields)


def specs_from_scene(scene: SceneModel) -> list[ObjectSpec]:
    """The scene's objects with their surfaces loaded and perception merged with the defaults."""
    return [
        ObjectSpec(
            o.name,
            scene_surfaces(scene, o),
            o.pose,
            o.scale,
            o.eps,
            o.material,
            o.dynamics,
            scene.perception.merged(o.perception),
        )
        for o in scene.objects
    ]


@dataclass
class _SiteObject:
    truth: TrueObject
    belief: Belief
    spec: ObjectSpec
    belief_mesh: ContactMesh  # published surfaces, local units
    surface_models: list[SurfaceModel]
    discovered: bool = False
    estimator: ObjectEstimator | None = None
    policy: CorrectionPolicy | None = None
    published: Published | None = None
    state: ObjectState | None = None
    revision: int = 0
    tracked: tuple | None = None  # (truth pose, estimator) last given to the estimator


class RemoteSite:
    """The simulation core (see module docstring).

    Parameters
    ----------
    specs : the objects (see :func:`specs_from_scene`)
    workspace : the scene's mapping between model units and the site frame
    seed : perception errors and sensor noise
    config : :class:`SiteConfig`; the robot's radius defaults to ``tool_radius_m``
    name : the site's name (``sender`` prefix)
    progress : called as ``progress(i, n, name, triangles, seconds)`` while meshes are built
    """

    def __init__(
        self,
        specs: Sequence[ObjectSpec],
        workspace: WorkspaceMapping | None = None,
        seed: int = 0,
        config: SiteConfig | None = None,
        tool_radius_m: float | None = None,
        name: str = "site",
        progress: Callable[[int, int, str, int, float], None] | None = None,
    ) -> None:
        self.config = config or SiteConfig()
        if tool_radius_m is not None and tool_radius_m != self.config.robot.radius_m:
            robot_cfg = RobotConfig(**{**self.config.robot.__dict__, "radius_m": tool_radius_m})
            self.config = SiteConfig(
                self.config.tick_s, self.config.truth_eps_factor, robot_cfg, self.config.estimation
            )
        self.workspace = workspace or WorkspaceMapping()
        self.seed = int(seed)
        self.name = name
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise ValueError("objects: names must be unique")
        self.objects: list[_SiteObject] = []
        for i, spec in enumerate(specs, 1):
            t0 = time.perf_counter()
            obj = self._build(spec)
            self.objects.append(obj)
            if progress is not None:
                tris = int(obj.truth.mesh.tree.triangles.shape[0])
                progress(i, len(specs), spec.name, tris, time.perf_counter() - t0)
        self.env = Environment([o.truth for o in self.objects])
        if self.objects:  # the estimator's kernels loaded now, not in the first contact
            warm_kernels(self.objects[0].belief_mesh, self.config.estimation,
                         self.config.robot.radius_m)  # fmt: skip
        # association (see _associate): the published meshes packed, and each estimate's row
        self._belief_meshes = PackedMeshes.from_meshes([o.belief_mesh for o in self.objects])
        self._belief_arrays = self._belief_meshes.arrays()
        self._placed = np.zeros((len(self.objects), PLACED_COLUMNS))
        self._placed_for: list[Similarity | None] = [None] * len(self.objects)
        self._row = np.empty(ROW)
        self._free = [o for o in self.objects if o.truth.free]  # dynamics are fixed
        self.robot = Robot(self.config.robot, np.random.default_rng([self.seed, 0x520B07]))
        if self.config.robot.start is None:
            self.robot.place(self.clear_start())
        stiffest = max((o.truth.material.stiffness for o in self.objects), default=0.0)
        damped = max((o.truth.material.damping for o in self.objects), default=0.0)
        stable = self.config.robot.max_stable_dt(stiffest, damped)
        self.substeps = max(1, math.ceil(self.config.tick_s / stable - 1e-9))
        self.time_s = 0.0
        self.ticks = 0
        self.model_seq = 0
        self._pending_dt = 0.0
        self._next_fit = self.config.estimation.fit_interval_s
        self._next_discovery = -math.inf  # the earliest discovery_s still to come
        self._queue: list[ModelUpdate] = []
        #: called with each model update the moment it is queued (inside ``step``), e.g. by
        #: the server to publish a correction at once instead of after a catch-up of many
        #: ticks; ``step`` still returns every update
        self.on_update: Callable[[ModelUpdate], None] | None = None
        #: contacts (readings), unassociated ones, ones given to the wrong object (judged
        #: against the truth, which the estimator never sees), fits, corrections sent
        self.counters = {
            "contacts": 0,
            "unassociated": 0,
            "misassociated": 0,
            "corrections": 0,
            "fits": 0,
            # fits whose pose was not published: too large a residual, or no better than
            # the accepted pose by more than chance (see ObjectEstimator.fit)
            "withheld_fits": 0,
            "chance_fits": 0,  # ... of them, the latter
        }

    @classmethod
    def from_scene(
        cls,
        scene: SceneModel,
        seed: int = 0,
        config: SiteConfig | None = None,
        progress: Callable[[int, int, str, int, float], None] | None = None,
    ) -> RemoteSite:
        return cls(
            specs_from_scene(scene),
            scene.workspace,
            seed,
            config,
            tool_radius_m=scene.tool.radius_m,
            name=scene.name,
            progress=progress,
        )

    # -- construction -----------------------------------------------------------------
    def _build(self, spec: ObjectSpec) -> _SiteObject:
        pose = Similarity.from_scene(spec.pose, spec.scale, self.workspace)
        eps = spec.eps * self.config.truth_eps_factor
        mesh = tessellate(spec.surfaces, eps)
        bound = float(mesh.stats.get("error_bound", eps))
        truth_mesh = ContactMesh.from_mesh(
            mesh.vertices, mesh.faces, mesh.normals, bound, pose.scale
        )
        truth = TrueObject(
            spec.name, spec.surfaces, spec.eps, spec.material, spec.dynamics, pose, truth_mesh
        )
        belief = perceive(truth, spec.perception, self.seed)
        if belief.noisy:
            bmesh = tessellate(belief.surfaces, eps)
            bbound = float(bmesh.stats.get("error_bound", eps))
            belief_mesh = ContactMesh.from_mesh(bmesh.vertices, bmesh.faces, bmesh.normals, bbound)
        else:
            belief_mesh = ContactMesh.from_mesh(mesh.vertices, mesh.faces, mesh.normals, bound)
        models = [s.to_model() for s in belief.surfaces]
        return _SiteObject(truth, belief, spec, belief_mesh, models)

    def clear_start(self, margin: float = 0.005) -> np.ndarray:
        """The workspace centre, or, if an object is there, the point straight above it
        ``margin`` (m) clear of every object: where the robot starts by default."""
        p = np.zeros(3)
        r = self.config.robot.radius_m
        for _ in range(1000):
            if not self.env.contacts(p, r + margin):
                return p
            p = p + np.array([0.0, 0.0, margin])
        return p

    # -- inputs --------------------------------------------------------------------------
    def command(self, position: Sequence[float], velocity: Sequence[float] | None = None) -> None:
        """The operator's commanded tool position (m, site frame) and optional velocity (m/s)."""
        self.robot.command(position, velocity)

    # -- time ------------------------------------------------------------------------------
    def step(self, dt: float) -> list[ModelUpdate]:
        """Advance by ``dt`` seconds (whole ticks; the remainder is carried over).

        Returns the model updates queued meanwhile, in sequence order.
        """
        tick = self.config.tick_s
        if dt == tick and self._pending_dt == 0.0:  # one whole tick (the arithmetic below)
            self._tick(tick)
            out, self._queue = self._queue, []
            return out
        if not (math.isfinite(dt) and dt >= 0):
            raise ValueError(f"dt: must be a finite number >= 0, got {dt!r}")
        self._pending_dt += dt
        n = int(math.floor(self._pending_dt / tick + 1e-9))
        self._pending_dt -= n * tick
        self._pending_dt = max(self._pending_dt, 0.0)
        for _ in range(n):
            self._tick(tick)
        out, self._queue = self._queue, []
        return out

    def _tick(self, tick: float) -> None:
        self.ticks += 1
        self.time_s = self.ticks * tick
        now = self.time_s
        if now + 1e-12 >= self._next_discovery:
            for obj in self.objects:
                if not obj.discovered and obj.belief.discovery_s <= now + 1e-12:
                    self._discover(obj)
            self._next_discovery = min(
                (o.belief.discovery_s for o in self.objects if not o.discovered), default=math.inf
            )
        # the robot's sub-steps, each followed by the free objects' (one kernel call)
        readings = self.robot.advance(tick / self.substeps, self.env, self.substeps)
        for obj in self._free:
            est = obj.estimator
            # perception tracks a free object: only a new pose changes what it perceives
            if est is None:
                continue
            tracked = obj.tracked
            if tracked is None or tracked[0] is not obj.truth.pose or tracked[1] is not est:
                est.set_perceived(obj.truth.pose.compose(obj.belief.error))
                obj.tracked = (obj.truth.pose, est)
        if readings:
            self._place_estimates()
            for reading in readings:
                self._associate(reading)
        if now + 1e-12 >= self._next_fit:
            self._next_fit += self.config.estimation.fit_interval_s
            self._fit_and_publish(now)

    def _place_estimates(self) -> None:
        """Refresh the estimates' rows of the association kernel's arrays (a row changes
        only when its estimate does)."""
        for k, obj in enumerate(self.objects):
            est = obj.estimator
            placed = est.estimate() if est is not None else None
            if placed is self._placed_for[k]:
                continue
            if est is not None and est.mesh is not obj.belief_mesh:  # never in this module
                raise RuntimeError(f"{obj.truth.name}: the estimator has another mesh")
            self._placed[k] = placement_row(est)
            self._placed_for[k] = placed

    def _associate(self, reading: ContactReading) -> None:
        """Give ``reading`` to the estimator of the object whose estimated surface it is
        nearest (:func:`nearest_estimate`), if it is within ``association_m``
        (:meth:`_place_estimates` first if an estimate changed)."""
        cfg = self.config.estimation
        r = self.config.robot.radius_m
        k, best_d = nearest_estimate(
            reading.tool, reading.normal, r, cfg.association_m, cfg.association_cos,
            self._placed, *self._belief_arrays, self._row,
        )  # fmt: skip
        counters = self.counters
        counters["contacts"] += 1
        if k < 0 or abs(best_d - r) > cfg.association_m:
            counters["unassociated"] += 1
            return
        if k != reading.true_index:  # diagnostics only: truth
            counters["misassociated"] += 1
        self.objects[k].estimator.observe(reading)

    def _fit_and_publish(self, now: float) -> None:
        for obj in self.objects:
            est = obj.estimator
            if est is None:
                continue
            fitted = est.fit()
            if fitted:
                self.counters["fits"] += 1
                if est.verdict != "accepted":
                    self.counters["withheld_fits"] += 1
                    self.counters["chance_fits"] += est.verdict == "chance"
            # the accepted fit only: one that no pose explains, or that explains the
            # contacts no better than chance, is not published
            pose = est.estimate()
            stiffness = est.stiffness if est.stiffness_ready else obj.published.stiffness
            reason = obj.policy.decide(now, obj.published, pose, stiffness)
            if reason is None:
                continue
            if not fitted and obj.truth.free:
                reason = "tracking"  # the object moved; the estimate did not change
            self._correct(obj, pose, stiffness, reason)

    # -- the published model ---------------------------------------------------------------
    def _state(self, obj: _SiteObject, pose: Similarity, stiffness: float) -> ObjectState:
        scene_pose, scale = pose.to_scene(self.workspace)
        # validated (not copied): a published material must decode at every peer
        material = MaterialModel(**{**obj.belief.material.model_dump(), "stiffness": stiffness})
        return ObjectState.model_construct(
            id=obj.truth.name,
            revision=obj.revision,
            surfaces=obj.surface_models,
            pose=scene_pose,
            scale=float(scale),
            material=material,
            eps=obj.spec.eps,
            dynamics=obj.spec.dynamics.kind,
        )

    def _queue_update(self, kind: str, fields: dict[str, Any]) -> None:
        self.model_seq += 1
        update = ModelUpdate(self.model_seq, kind, fields)
        self._queue.append(update)
        if self.on_update is not None:
            self.on_update(update)

    def _discover(self, obj: _SiteObject) -> None:
        obj.discovered = True
        perceived = obj.truth.pose.compose(obj.belief.error)
        k = obj.belief.material.stiffness
        if obj.estimator is None:
            obj.estimator = ObjectEstimator(
                obj.belief_mesh,
                perceived,
                k,
                self.config.robot.radius_m,
                self.config.estimation,
                model_sigma=obj.belief.shape_sigma,
                correlation=shape_correlation(obj.belief.surfaces),
            )
            obj.policy = CorrectionPolicy(self.config.estimation, obj.estimator.probes)
        else:
            obj.estimator.set_perceived(perceived)
        obj.published = Published(obj.estimator.estimate(), obj.estimator.stiffness)
        obj.revision += 1
        obj.state = self._state(obj, obj.published.pose, obj.published.stiffness)
        self._queue_update("object_upsert", {"object": obj.state})

    def _correct(self, obj: _SiteObject, pose: Similarity, stiffness: float, reason: str) -> None:
        old = obj.published
        obj.revision += 1
        obj.published = Published(pose, stiffness)
        obj.state = self._state(obj, pose, stiffness)
        est = obj.estimator
        fields: dict[str, Any] = {"id": obj.truth.name, "revision": obj.revision, "reason": reason}
        if surface_shift(old.pose, pose, est.probes) > 0 or old.pose.scale != pose.scale:
            fields["pose"] = obj.state.pose
            fields["scale"] = obj.state.scale
        if stiffness != old.stiffness:
            fields["material"] = obj.state.material
        fields["contacts"] = est.total_samples
        if est.residual_m is not None:
            fields["residual_mm"] = est.residual_m * 1e3
        self.counters["corrections"] += 1
        self._queue_update("model_correction", fields)

    def forget(self, name: str) -> None:
        """Perception loses ``name``: it is removed from the model (``object_remove``)."""
        obj = self.objects[self.env.index(name)]
        if not obj.discovered:
            return
        obj.discovered = False
        obj.belief = dataclasses.replace(obj.belief, discovery_s=math.inf)
        obj.state = None
        obj.published = None
        obj.estimator = None
        obj.policy = None
        obj.revision += 1
        self._queue_update("object_remove", {"id": name, "revision": obj.revision})

    def rediscover(self, name: str) -> None:
        """Perception finds ``name`` again at the next tick (a fresh estimate, new revision)."""
        obj = self.objects[self.env.index(name)]
        if obj.discovered:
            return
        obj.belief = dataclasses.replace(obj.belief, discovery_s=self.time_s)
        self._next_discovery = min(self._next_discovery, self.time_s)

    def snapshot(self) -> tuple[int, list[ObjectState]]:
        """``(model_seq, objects)``: the published model, current to that sequence number."""
        return self.model_seq, [o.state for o in self.objects if o.state is not None]

    # -- introspection (tests, experiments, benchmarks) ---------------------------------------
    def object_names(self) -> list[str]:
        return [o.truth.name for o in self.objects]

    def truth_pose(self, name: str) -> Similarity:
        return self.objects[self.env.index(name)].truth.pose

    def published_pose(self, name: str) -> Similarity | None:
        obj = self.objects[self.env.index(name)]
        return obj.published.pose if obj.published is not None and obj.discovered else None

    def model_error(self, name: str) -> dict[str, float]:
        """How far the published model of ``name`` is from the truth.

        ``surface_mm``: the largest normal displacement between where the published
        and the true pose put the object's surface (:func:`surface_shift`; what a
        user can feel); ``pose_mm``: the largest displacement of a bounding-box
        corner (counts motions of a surface along itself too); ``stiffness``:
        relative error of the published stiffness. NaN before discovery.
        """
        obj = self.objects[self.env.index(name)]
        if obj.published is None or not obj.discovered:
            return {"surface_mm": math.nan, "pose_mm": math.nan, "stiffness": math.nan}
        # the published surfaces are the true ones (plus noise) in the same local
        # coordinates: a local point belongs at truth.pose(x) and is shown at published(x)
        true, pub = obj.truth.pose, obj.published.pose
        lo, hi = obj.belief_mesh.tree.box_lo[0], obj.belief_mesh.tree.box_hi[0]
        corners = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )
        k_true = obj.truth.material.stiffness
        return {
            "surface_mm": surface_shift(true, pub, obj.estimator.probes) * 1e3,
            "pose_mm": true.displacement(pub, corners) * 1e3,
            "stiffness": float(abs(obj.published.stiffness - k_true) / k_true),
        }

    def robot_state(self) -> dict[str, Any]:
        """The robot's state as :class:`protocol.remote.RobotState` fields (site frame, SI)."""
        r = self.robot
        contact = self.objects[r.contact_index].truth.name if r.contact_index >= 0 else None
        return {
            "time_s": self.time_s,
            "position": r.position,
            "velocity": r.velocity,
            "force": r.measured_force,
            "contact_object": contact,
            "commanded": r.target,
        }


__all__ = ["ModelUpdate", "ObjectSpec", "RemoteSite", "SiteConfig", "specs_from_scene"]
