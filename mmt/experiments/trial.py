"""One latency trial in virtual time: operator, emulated link and remote site in lockstep.

:func:`run_trial` runs the standard trial (free motion, contact with the table,
hold, slide, release - repeated every :data:`CYCLE_S` seconds) with the scripted
sim hand on the demo scene, in one of three modes:

* ``direct`` - position-force bilateral: the operator sends the device position
  (``operator_command``), the site returns its robot state (``robot_state``,
  1 kHz) and the operator renders the *measured remote contact force*. No
  passivity control.
* ``tdpa`` - the same with a time-domain passivity observer/controller on both
  ports: at the operator's device (position in, force out: the delayed loop seen
  from the device is one one-port, so its observer sees the energy the delay
  generates; the predictive force-limiting controller of
  :mod:`mmt.experiments.tdpa`) and, with :mod:`operator_client.passivity`'s
  H&R controller, at the
  site's command port (the commanded position's energy against the measured
  force; its damper force ``-alpha v`` becomes a target shift ``-alpha v / kp``
  through the robot's PD gain).
* ``mmt`` - model-mediated: the operator renders the *local model* (meshes
  tessellated from the NURBS the site publishes, at each object's eps) with the
  finger-proxy renderer; the site's ``object_upsert`` / ``model_correction``
  messages are applied through :class:`operator_client.blend.ModelUpdater`
  (force-continuous). No force comes over the link.

Time: one tick ``dt`` (1 ms) advances, in this order, (1) delivery of the
up-link messages whose release time has come to the site, (2) the site
(``RemoteSite.step(dt)``), whose messages enter the down link, (3) delivery of
the down-link messages due, (4) the operator (sim hand, renderer, command into
the up link, optionally thinned by the perceptual deadband). Every message
crosses the link as its wire bytes (:mod:`protocol.remote` envelopes,
``encode_message`` / ``decode_message``); a message sent at ``t`` with release
time ``r`` (:class:`services.link.models.DelayLine`) is handed over at the
first tick ``>= r``. Nothing reads a clock: equal configs give equal results,
bit for bit.

**Truth.** The displayed force is compared with the force of the *true*
environment at the same device position: a second proxy renderer on the scene
file's objects (true poses and stiffnesses; the site's perception error is
applied on top of these), stepped with the same device positions, zero delay.

Units: SI, site frame (= device frame: metres from the workspace centre).
"""

from __future__ import annotations

import bisect
import copy
import functools
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from mmt.experiments.tdpa import PredictivePortController
from operator_client.blend import ModelUpdater
from operator_client.devices.sim import HandParams, SimDevice, Trajectory
from operator_client.model_source import LocalTessellation
from operator_client.passivity import PassivityController
from operator_client.proxy import ProxyRenderer
from operator_client.remote_source import (
    RESCALE_TOLERANCE,
    scene_object,
    surfaces_digest,
)
from operator_client.world import (
    Material,
    ObjectGeometry,
    Pose,
    World,
    WorldObject,
    geometry_from_mesh,
)
from protocol.deadband import DeadbandEncoder, check_deadband
from protocol.errors import UsageError
from protocol.messages import PROTOCOL_VERSION
from protocol.remote import (
    LIMITS,
    MAX_COMMAND_BYTES,
    MAX_COORDINATE,
    ModelCorrection,
    ObjectRemove,
    ObjectUpsert,
    decode_message,
    encode_message,
    encode_robot_state,
)
from protocol.scene import SceneModel, load_scene
from services.link.models import DelayLine
from services.link.profiles import LinkProfile, profile_for_rtt
from services.remote_site.estimation import surface_probes, surface_shift
from services.remote_site.frames import Similarity
from services.remote_site.site import RemoteSite

MODES = ("direct", "tdpa", "mmt")


def _demo_scene() -> Path:
    """``scenes/demo.yaml``: beside the packages in a source checkout (editable install),
    else in the working directory (an installed wheel has no ``scenes/``; the README's
    commands run from the repository root, like ``mmt demo``'s relative default)."""
    beside = Path(__file__).resolve().parents[2] / "scenes" / "demo.yaml"
    return beside if beside.is_file() else Path("scenes", "demo.yaml").resolve()


DEMO_SCENE = _demo_scene()
CYCLE_S = 5.0  # one press-hold-slide-release cycle
CONTACT_OBJECT = "table"
#: the standard trial on the table (site frame, m): slide from A to B at y = 0, clear of
#: the four shapes (nearest, the sphere, is 19 mm away)
SLIDE_FROM = (-0.008, 0.0)
SLIDE_TO = (0.008, 0.0)
ABOVE_M = 0.006  # free-motion height above the (true) table surface
PRESS_M = 0.008  # the hand intends to be this far below the surface: ~1.5-3 N on the table
#: convergence: the operator's model of the contact object within these of the truth
CONVERGED_SURFACE_MM = 0.5
CONVERGED_STIFFNESS = 0.10
#: stability: energy generated at the operator's device port beyond this (J) = unstable
ENERGY_LIMIT_J = 0.02
#: ... or the force oscillation (RMS of its 5-50 Hz band) grows 2x from the first to the
#: last quarter of the trial and exceeds this (N) there
OSCILLATION_LIMIT_N = 0.3
#: the tdpa site port's damper cap, N s/m: below 2 m / T = 200 N s/m for the 0.1 kg sim
#: hand at 1 kHz (a larger sampled damper is itself unstable)
TDPA_MAX_DAMPING = 100.0
#: the tdpa operator port (mmt.experiments.tdpa.PredictivePortController): damping beyond
#: taking the force's along-motion component away, N s/m (the Falcon's rendering spec,
#: operator_client.passivity.MAX_DAMPING), and its velocity window (1: backward difference;
#: longer windows lag and, measured, generate more: 8 samples gave 267 mJ at 2 s RTT)
TDPA_OP_DAMPING = 20.0
TDPA_OP_WINDOW = 1
#: the sim hand reports exact positions here (the loop's sim device rounds them to a Falcon
#: encoder count, 38 um): the baselines were calibrated on exact positions, and with 38 um
#: counts the tdpa baseline's velocity estimate lets it generate 30 mJ at 100 ms RTT (judged
#: unstable) against 3.6 mJ exact (measured, 4 s trial on the table): a known limit; the
#: predictive controller does not lift it (20 s, 38 um: 125 mJ at 100 ms with the backward
#: difference, 16 mJ at 100 ms but 146 mJ at 2 s with a 4-sample window)
HAND_RESOLUTION_M = 0.0
SENDER_OP = "operator/exp"
SENDER_SITE = "site/exp"


@dataclass(frozen=True)
class TrialConfig:
    """One run. ``seed`` drives the hand's tremor, the link's jitter/loss and the site's
    sensor noise (the site's perception error is the scene's, fixed); ``trial`` is the
    repetition index that, with ``base_seed``, makes it."""

    mode: str
    rtt_ms: float
    trial: int = 0
    duration_s: float = 20.0
    deadband: float = 0.0
    profile: LinkProfile | None = None  # jitter/loss/bandwidth shape; delays set from rtt_ms
    scene: str = str(DEMO_SCENE)
    base_seed: int = 0
    dt: float = 0.001
    record: bool = False  # keep the per-tick series (plots)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise UsageError(f"mode: must be one of {', '.join(MODES)}, got {self.mode!r}")
        if not (math.isfinite(self.rtt_ms) and 0 <= self.rtt_ms <= 600_000):
            raise UsageError(f"rtt: must be in [0, 600000] ms, got {self.rtt_ms!r}")
        if not (math.isfinite(self.duration_s) and 1.0 <= self.duration_s <= 3600):
            raise UsageError(f"duration: must be in [1, 3600] s, got {self.duration_s!r}")
        check_deadband(self.deadband)

    @property
    def seed(self) -> int:
        return int(np.random.SeedSequence([self.base_seed, self.trial]).generate_state(1)[0])

    def link(self) -> LinkProfile:
        """The link: the profile's shape with each direction's delay set to ``rtt_ms / 2``."""
        if self.profile is None:
            return profile_for_rtt(self.rtt_ms)
        half = self.rtt_ms / 2
        return self.profile.model_copy(
            update={
                "up": self.profile.up.model_copy(update={"delay_ms": half}),
                "down": self.profile.down.model_copy(update={"delay_ms": half}),
            }
        )


@dataclass
class TrialResult:
    config: TrialConfig
    metrics: dict[str, Any]
    series: dict[str, np.ndarray] = field(default_factory=dict)
    wall_s: float = 0.0


# -- per-process caches (deterministic: they change speed, never results) -------------------


@functools.lru_cache(maxsize=4)
def _scene(path: str) -> SceneModel:
    return load_scene(path)


@functools.lru_cache(maxsize=4)
def _site_template(path: str) -> RemoteSite:
    return RemoteSite.from_scene(_scene(path), seed=0)


_MESHES: dict[tuple[str, str], Any] = {}


def _mesh(path: str, state: Any) -> Any:
    """The operator's mesh of a published object (model units), tessellated once per
    process for each distinct surface set and eps (``surfaces_digest``)."""
    key = (path, surfaces_digest(state))
    if key not in _MESHES:
        if len(_MESHES) > 64:
            _MESHES.clear()
        _MESHES[key] = LocalTessellation().mesh(_scene(path), scene_object(state))
    return _MESHES[key]


@functools.lru_cache(maxsize=4)
def _truth_geometries(path: str) -> tuple[ObjectGeometry, ...]:
    scene = _scene(path)
    tess = LocalTessellation()
    return tuple(
        geometry_from_mesh(tess.mesh(scene, o), o.scale, scene.workspace) for o in scene.objects
    )


def truth_world(path: str) -> World:
    """The scene file's objects where they really are, with their true materials."""
    return World.from_scene(_scene(path), list(_truth_geometries(path)))


# -- the script ---------------------------------------------------------------------------------


def standard_trajectory(surface_z: float, duration_s: float, start: np.ndarray) -> Trajectory:
    """Free motion, contact, hold, slide, release, repeated every :data:`CYCLE_S` s.

    ``surface_z`` is the true table height of the tool-sphere *centre* at contact (m).
    """
    ax, ay = SLIDE_FROM
    bx, by = SLIDE_TO
    up_a = (ax, ay, surface_z + ABOVE_M)
    dn_a = (ax, ay, surface_z - PRESS_M)
    dn_b = (bx, by, surface_z - PRESS_M)
    up_b = (bx, by, surface_z + ABOVE_M)
    pts: list[tuple[float, tuple[float, ...]]] = [(0.0, tuple(start)), (0.4, up_a)]
    cycles = max(1, math.ceil(duration_s / CYCLE_S))
    for c in range(cycles):
        t0 = c * CYCLE_S
        pts += [
            (t0 + 0.5, up_a),  # free motion ends above A
            (t0 + 1.0, dn_a),  # contact
            (t0 + 2.0, dn_a),  # hold
            (t0 + 3.5, dn_b),  # slide
            (t0 + 4.0, dn_b),  # hold
            (t0 + 4.4, up_b),  # release
            (t0 + 4.9, up_a),  # free motion back
        ]
    return Trajectory(pts, "latency-trial")


# -- the operator side ---------------------------------------------------------------------------


class _LocalModel:
    """The operator's model of the remote site (mmt): slots in a haptic world, fed by
    the model topic, rendered through a :class:`ModelUpdater`."""

    def __init__(self, path: str, scene: SceneModel, capacity: int, radius: float) -> None:
        self.path = path
        self.ws = scene.workspace
        # empty slots have no mesh (not remote_source's far-away placeholder triangle: a
        # single-sided triangle counts everything behind it as inside, and the proxy's
        # depenetration would push it there)
        self.world = World(
            [WorldObject(f"_slot{i}", Pose(), Material(1000.0), None) for i in range(capacity)]
        )
        self.renderer = ProxyRenderer(self.world, radius)
        self.updater = ModelUpdater(self.renderer)
        self.slots: dict[str, int] = {}
        self.states: dict[str, dict[str, Any]] = {}  # id -> pose, scale, material, eps, surfaces
        self.built_scale: dict[str, float] = {}

    def _geometry(self, oid: str) -> ObjectGeometry:
        s = self.states[oid]
        state = s["state"]
        mesh = _mesh(self.path, state)
        self.built_scale[oid] = s["scale"]
        return geometry_from_mesh(mesh, s["scale"], self.ws)

    def apply(self, msg: Any) -> None:
        u = self.updater
        if isinstance(msg, ObjectUpsert):
            st = msg.object
            self.states[st.id] = {
                "state": st,
                "pose": st.pose,
                "scale": st.scale,
                "material": st.material,
            }
            k = self.slots.get(st.id)
            if k is None:
                k = len(self.slots)
                if k >= len(self.world):
                    return
                self.slots[st.id] = k
            u.request_material(k, Material.from_model(st.material))
            u.request_pose(k, Pose.from_scene(st.pose, self.ws))
            u.request_geometry(k, self._geometry(st.id))
        elif isinstance(msg, ModelCorrection):
            k = self.slots.get(msg.id)
            s = self.states.get(msg.id)
            if k is None or s is None:
                return
            if msg.pose is not None:
                s["pose"] = msg.pose
            if msg.scale is not None:
                s["scale"] = msg.scale
            if msg.material is not None:
                s["material"] = msg.material
                u.request_material(k, Material.from_model(msg.material))
            if msg.scale is not None and (
                abs(msg.scale / self.built_scale[msg.id] - 1.0) > RESCALE_TOLERANCE
            ):
                u.request_geometry(k, self._geometry(msg.id))
            if msg.pose is not None:
                u.request_pose(k, Pose.from_scene(s["pose"], self.ws))
        elif isinstance(msg, ObjectRemove):
            k = self.slots.get(msg.id)
            if k is not None:
                u.request_geometry(k, None)
                self.states.pop(msg.id, None)

    def pose_of(self, oid: str) -> Similarity | None:
        s = self.states.get(oid)
        if s is None:
            return None
        return Similarity.from_scene(s["pose"], s["scale"], self.ws)

    def stiffness_of(self, oid: str) -> float | None:
        s = self.states.get(oid)
        return None if s is None else float(s["material"].stiffness)


#: a message released at r is due at the first tick t with r <= t + this (float slack)
_DUE_SLACK = 1e-12
_NOTHING: list[bytes] = []  # no arrivals (never appended to)


class _Link:
    """One direction: wire bytes held until their release time (send order kept)."""

    def __init__(self, line: DelayLine) -> None:
        self.line = line
        self._release = line.release_time
        self.queue: list[tuple[float, int, bytes]] = []
        self.sent = 0
        self._n = 0

    def send(self, t: float, data: bytes) -> None:
        self.sent += 1
        r = self._release(t, len(data))
        if r is None:
            return
        n = self._n = self._n + 1
        q = self.queue
        if not q or q[-1][0] <= r:
            q.append((r, n, data))
        else:  # reordering links: keep the queue sorted by release time
            bisect.insort(q, (r, n, data))

    def due(self, t: float) -> list[bytes]:
        q = self.queue
        limit = t + _DUE_SLACK
        if not q or q[0][0] > limit:
            return []
        if len(q) == 1 or q[1][0] > limit:  # the usual case: one message
            return [q.pop(0)[2]]
        n = 2
        while n < len(q) and q[n][0] <= limit:
            n += 1
        out = [d for _, _, d in q[:n]]
        del q[:n]
        return out


def _oscillation(force: np.ndarray, dt: float) -> float:
    """RMS (N) of the 5-50 Hz band of a force magnitude series (FFT band-pass)."""
    if force.size < 16:
        return 0.0
    spec = np.fft.rfft(force - force.mean())
    freq = np.fft.rfftfreq(force.size, dt)
    spec[(freq < 5.0) | (freq > 50.0)] = 0.0
    return float(np.sqrt(np.mean(np.fft.irfft(spec, force.size) ** 2)))


SERIES_KEYS = (
    "t op_x op_y op_z rob_x rob_y rob_z f_disp f_true f_disp_z f_true_z pen_mm energy "
    "f_err up down model_rx model_mm model_k"
).split()
#: the series :meth:`OperatorSide.tick` writes, in its row's order
_OPERATOR_COLUMNS = (
    "t op_x op_y op_z f_disp f_true f_disp_z f_true_z f_err energy up model_rx model_mm model_k"
).split()
#: the types the operator accepts from the site (the heartbeat only in real time)
DOWN_TYPES = frozenset({"robot_state", "object_upsert", "object_remove", "model_correction"})
LIMIT_DOWN = max(LIMITS[t] for t in DOWN_TYPES)


@dataclass(frozen=True)
class TrialSetup:
    """What both sides of a trial derive from its config (seeds, the scene, the script)."""

    rng_seeds: np.ndarray  # (4,) uint32: site sensor noise, up link, down link, hand
    radius: float
    kp: float
    contact: int  # index of CONTACT_OBJECT in the site's objects
    surface_z: float
    k_true: float
    truth_pose: Similarity
    probes: tuple[np.ndarray, np.ndarray]  # surface probes of the contact object (local)
    start: np.ndarray  # (3,) the robot's (and the hand's) start, m
    n_objects: int


def trial_setup(cfg: TrialConfig) -> TrialSetup:
    """The trial's seeds and geometry, from the site template (no site is stepped)."""
    scene = _scene(cfg.scene)
    site = _site_template(cfg.scene)
    ws = scene.workspace
    radius = site.config.robot.radius_m
    contact = site.object_names().index(CONTACT_OBJECT)
    table = scene.objects[[o.name for o in scene.objects].index(CONTACT_OBJECT)]
    return TrialSetup(
        rng_seeds=np.random.SeedSequence(cfg.seed).generate_state(4),
        radius=radius,
        kp=site.config.robot.kp,
        contact=contact,
        surface_z=float(ws.point_to_metres(np.array(table.pose.position))[2]) + radius,
        k_true=float(table.material.stiffness),
        truth_pose=site.truth_pose(CONTACT_OBJECT),
        # = the site estimator's probes (surface_probes of the same belief mesh)
        probes=surface_probes(site.objects[contact].belief_mesh),
        start=site.robot.position.copy(),
        n_objects=len(site.object_names()),
    )


def make_site(cfg: TrialConfig, setup: TrialSetup) -> RemoteSite:
    """The trial's remote site: the scene's template with the trial's sensor-noise seed."""
    site = copy.deepcopy(_site_template(cfg.scene))
    site.robot.rng = np.random.default_rng([int(setup.rng_seeds[0]), 0x520B07])
    return site


def encode_operator_command(sender: str, seq: int, sent: float, position: Any) -> bytes:
    """The bytes of an :class:`OperatorCommand` without a velocity, without building the
    model (the 1 kHz path): the same bytes as ``encode_message(OperatorCommand(...))``
    (tested), like :func:`protocol.remote.encode_robot_state` for the robot state."""
    return _PACKER.pack(
        {
            "version": PROTOCOL_VERSION,
            "type": "operator_command",
            "sender": sender,
            "seq": seq,
            "sent": sent,
            "position": [float(position[0]), float(position[1]), float(position[2])],
        }
    )


#: msgpack.packb(..., use_bin_type=True)'s packer, made once (packb makes one a call; pack
#: runs under the GIL start to end, so threads may share it)
_PACKER = msgpack.Packer(use_bin_type=True)


def _well_formed_vec3(
    data: bytes, kind: str, name: str, max_bytes: int
) -> tuple[float, float, float] | None:
    """Field ``name`` of a well-formed ``kind`` message (see :func:`fast_vec3`), else None."""
    if len(data) > max_bytes:
        return None
    try:
        obj = msgpack.unpackb(data, raw=False, max_str_len=max_bytes, max_ext_len=0, use_list=False)
    except (ValueError, msgpack.UnpackException, TypeError):
        return None
    if not (
        type(obj) is dict
        and obj.get("type") == kind
        and type(obj.get("version")) is int
        and obj["version"] == PROTOCOL_VERSION
    ):
        return None
    v = obj.get(name)
    if not (type(v) is tuple and len(v) == 3):  # (arrays unpack as tuples: use_list)
        return None
    a, b, c = v
    if not (type(a) is float and type(b) is float and type(c) is float):
        return None
    if abs(a) <= MAX_COORDINATE and abs(b) <= MAX_COORDINATE and abs(c) <= MAX_COORDINATE:
        return (a, b, c)  # (NaN fails the comparison)
    return None


def fast_vec3(data: bytes, kind: str, name: str, max_bytes: int) -> tuple[float, float, float]:
    """Field ``name`` (a 3-vector) of a ``kind`` message's wire bytes, for the two 1 kHz
    streams (``operator_command`` position, ``robot_state`` force).

    A well-formed message (the trial's own encoders make only those) takes a short path:
    bounded unpack, type, version and the field's three finite numbers checked (the
    pydantic validation of every envelope field costs more than the rest of a tick);
    anything else goes through :func:`protocol.remote.decode_message`, so a message it
    would reject raises the same :class:`RemoteMessageError`.
    """
    v = _well_formed_vec3(data, kind, name, max_bytes)
    if v is not None:
        return v
    return getattr(decode_message(data, max_bytes, (kind,)), name)


class OperatorSide:
    """The operator's side of a trial, one tick at a time: the one implementation that the
    virtual-time loop (:func:`run_trial`) and the real-time run
    (:mod:`mmt.experiments.realtime`) both drive.

    Per tick the driver hands over the site's messages that arrived
    (:meth:`receive`, wire bytes), then calls :meth:`tick`, which steps the sim hand,
    the renderer (mmt: the local model; direct/tdpa: the last remote force), the
    operator-port passivity observer (tdpa: and controller), the truth renderer and
    the deadband, records row ``i`` of the per-tick series and returns the command's
    wire bytes (or None when the deadband holds it back). Nothing here reads a clock.
    """

    def __init__(
        self, cfg: TrialConfig, setup: TrialSetup, n_ticks: int, live: bool = True
    ) -> None:
        self.cfg = cfg
        self.setup = setup
        self.dt = cfg.dt
        self.mode = cfg.mode
        scene = _scene(cfg.scene)
        self.hand = SimDevice(
            standard_trajectory(setup.surface_z, cfg.duration_s, setup.start),
            cfg.dt,
            int(setup.rng_seeds[3]),
            HandParams(),
            resolution=HAND_RESOLUTION_M,
        )
        self.truth = ProxyRenderer(truth_world(cfg.scene), setup.radius)
        self.model = (
            _LocalModel(cfg.scene, scene, setup.n_objects, setup.radius)
            if cfg.mode == "mmt"
            else None
        )
        # the operator-port observer, every mode (reported): E = -sum F_held . dx (J), the
        # energy the hand put into the rest of the system; only tdpa controls it, with the
        # predictive force-limiting controller (mmt.experiments.tdpa: H&R's capped damper
        # acting after the deficit let the delayed force push the hand, 37.6 mJ at 2 s RTT)
        self.op_pc = (
            PredictivePortController(TDPA_OP_DAMPING, TDPA_OP_WINDOW)
            if cfg.mode == "tdpa"
            else None
        )
        self.energy = 0.0
        self._held = (0.0, 0.0, 0.0)  # the force sent last tick (N)
        self._x = np.zeros(3)  # the device sample, reused every tick
        self._x_prev: tuple[float, float, float] | None = None
        self.deadband = DeadbandEncoder(cfg.deadband) if cfg.deadband > 0 else None
        self.remote_force = np.zeros(3)
        self.cmd_seq = 0
        self.model_mm = self.model_k = math.nan
        self.changed = 0
        # the operator's per-tick columns in one table, one row write per tick; S holds
        # every series (these as column views) under its name
        self._table = np.zeros((n_ticks, len(_OPERATOR_COLUMNS)))
        self._row = [0.0] * len(_OPERATOR_COLUMNS)
        # live (real time: the driver reads S as it goes): each row into the table at once;
        # else (the virtual loop) the rows are kept and written by finish()
        self._rows: list[tuple[float, ...]] | None = None if live else []
        self.S = {k: np.zeros(n_ticks) for k in SERIES_KEYS}
        for j, k in enumerate(_OPERATOR_COLUMNS):
            self.S[k] = self._table[:, j]

    def receive(self, arrivals: list[bytes]) -> None:
        """Apply this tick's messages from the site (robot state or model updates)."""
        changed = 0
        model = self.model
        for data in arrivals:
            force = _well_formed_vec3(data, "robot_state", "force", LIMIT_DOWN)
            if force is not None:  # the 1 kHz stream's short path (fast_vec3)
                self.remote_force[:] = force
                continue
            msg = decode_message(data, LIMIT_DOWN, DOWN_TYPES)
            if msg.type == "robot_state":
                self.remote_force[:] = msg.force
            elif model is not None:
                model.apply(msg)
                changed += 1
        self.changed = changed
        if model is not None and changed:
            pose = model.pose_of(CONTACT_OBJECT)
            if pose is not None:
                st = self.setup
                self.model_mm = surface_shift(st.truth_pose, pose, st.probes) * 1e3
                self.model_k = abs(model.stiffness_of(CONTACT_OBJECT) - st.k_true) / st.k_true

    def tick(self, i: int, t: float) -> bytes | None:
        """Operator tick ``i`` (session time ``(i + 1) dt``) at link time ``t``: see the class."""
        dt = self.dt
        x = self._x
        self.hand.read_position(x)  # the loop's per-tick read (one compiled call)
        x0, x1, x2 = x.tolist()
        finite = math.isfinite(x0) and math.isfinite(x1) and math.isfinite(x2)
        if self.model is not None:
            updater = self.model.updater
            # a finite float64 (3,) sample needs no re-check (step() raises on anything else)
            force = updater.step_checked(x, dt) if finite else updater.step(x, dt)
        else:
            force = self.remote_force
        if self.op_pc is not None:
            # the renderers' outputs and the sample are float64 (3,): no copies needed
            out = self.op_pc.step_into(force, x, dt)
            self.energy = self.op_pc.energy
            o0, o1, o2 = out.tolist()
        else:
            xp = self._x_prev
            o0, o1, o2 = force.tolist()
            if xp is not None:
                h0, h1, h2 = self._held
                self.energy -= h0 * (x0 - xp[0]) + h1 * (x1 - xp[1]) + h2 * (x2 - xp[2])
            out = force
            self._held = (o0, o1, o2)
            self._x_prev = (x0, x1, x2)
        self.hand.set_force(out)
        truth = self.truth
        f_true = truth.step_unchecked(x, dt) if finite else truth.step(x, dt)
        send = True
        if self.deadband is not None:
            send = self.deadband.offer(x)
        data = None
        if send:
            self.cmd_seq += 1
            data = encode_operator_command(SENDER_OP, self.cmd_seq, t, (x0, x1, x2))
        g0, g1, g2 = f_true.tolist()
        d0, d1, d2 = o0 - g0, o1 - g1, o2 - g2
        row = self._row
        row[0] = (i + 1) * dt  # operator session time
        row[1], row[2], row[3] = x0, x1, x2
        row[4] = math.sqrt(o0 * o0 + o1 * o1 + o2 * o2)
        row[5] = math.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
        row[6], row[7] = o2, g2
        row[8] = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        row[9] = self.energy
        row[10] = 1.0 if send else 0.0
        row[11] = self.changed
        row[12], row[13] = self.model_mm, self.model_k
        rows = self._rows
        if rows is None:
            self._table[i] = row
        else:
            rows.append(tuple(row))
        return data

    def finish(self) -> None:
        """Write the kept rows into the series (not live: after the last tick)."""
        rows = self._rows
        if rows:
            self._table[: len(rows)] = rows
            rows.clear()


class SitePort:
    """The site's side of the command port, once per site tick: the held command (zero-order
    hold of the last ``operator_command``) and, in tdpa, the site-port passivity controller.
    The virtual loop and the real-time site (:mod:`mmt.experiments.realtime`) both use it.
    """

    def __init__(self, cfg: TrialConfig, kp: float) -> None:
        self.kp = kp
        #: the zero-order hold (protocol.deadband.HoldReconstructor's, without its copy to an
        #: array: the robot's command makes one): the last position received, None before
        self.held: tuple[float, float, float] | None = None
        self.received = 0
        self.pc = (
            PassivityController(3, TDPA_MAX_DAMPING, bound_to_force=False)
            if cfg.mode == "tdpa"
            else None
        )
        self._applied: Any = None  # the held value last commanded (direct, mmt)
        self._target = np.zeros(3)  # tdpa: the held value as the controller's float64 input

    def receive(self, position: Any) -> None:
        """A command's position reached the site (m, site frame)."""
        self.held = (float(position[0]), float(position[1]), float(position[2]))
        self.received += 1

    def apply(self, site: RemoteSite, dt: float) -> None:
        """Command ``site`` for its next tick (before ``site.step``)."""
        held = self.held
        if held is None:
            return
        if self.pc is None:
            # the same held value again commands the same target (the robot keeps it)
            if held is not self._applied:
                self._applied = held
                site.command(held)
            return
        target = self._target
        target[0], target[1], target[2] = held
        # site port: whoever drives the commanded position feels the contact force f
        # back through the robot's PD, so the port's observed energy is
        # -sum f . dx_cmd (>= 0 for a passive remote); the damper force -alpha v the
        # PC adds becomes a target shift -alpha v / kp through the PD gain
        # (step_into: step's numbers without its copies; f and target are float64 (3,))
        f = site.robot.measured_force
        c0, c1, c2 = self.pc.step_into(f, target, dt).tolist()
        f0, f1, f2 = f.tolist()
        h0, h1, h2 = held
        kp = self.kp
        site.command((h0 + (c0 - f0) / kp, h1 + (c1 - f1) / kp, h2 + (c2 - f2) / kp))


def run_trial(config: TrialConfig) -> TrialResult:
    """Run one trial (see the module docstring); metrics as :func:`trial_metrics` defines."""
    wall0 = time.perf_counter()
    cfg = config
    dt = cfg.dt
    n_ticks = int(round(cfg.duration_s / dt))
    setup = trial_setup(cfg)
    site = make_site(cfg, setup)
    rng_seeds = setup.rng_seeds

    link = cfg.link()
    up = _Link(DelayLine(link.up, int(rng_seeds[1])))
    down = _Link(DelayLine(link.down, int(rng_seeds[2])))
    op = OperatorSide(cfg, setup, n_ticks, live=False)
    S = op.S
    mode = cfg.mode
    port = SitePort(cfg, setup.kp)
    robot_seq = 0
    first_contact_s = math.nan

    # the operator joins when the site's first message reaches it (its model, or the robot
    # state it renders): the hand starts the script then, and the series run from there
    joined_at = -1
    join_limit = int(round((link.rtt_ms / 1000 + 60.0) / dt))
    # per tick, the site's columns (rob_x, rob_y, rob_z, pen_mm, down), into S at the end
    site_rows: list[tuple[float, float, float, float, int]] = []
    record = site_rows.append
    up_q, down_q = up.queue, down.queue
    send_up, send_down = up.send, down.send
    stiffness = [o.truth.material.stiffness for o in site.objects]
    direct = mode != "mmt"
    i = -1
    g = 0
    while i < n_ticks - 1:
        g += 1
        t = g * dt
        if joined_at >= 0:
            i += 1
        elif g > join_limit:
            raise UsageError(
                "link: the operator heard nothing from the site within 60 s + RTT "
                "(is every message lost?)"
            )
        # (1) commands reach the site
        if up_q and up_q[0][0] <= t + _DUE_SLACK:
            for data in up.due(t):
                port.receive(fast_vec3(data, "operator_command", "position", MAX_COMMAND_BYTES))
        port.apply(site, dt)
        # (2) the site
        updates = site.step(dt)
        n_down = 0  # messages the site sent this tick (recorded once the operator joined)
        for upd in updates:
            send_down(t, encode_message(upd.to_message(SENDER_SITE, t)))
            n_down += 1
        rob = site.robot
        position = rob.position.tolist()
        if direct:
            robot_seq += 1
            send_down(
                t,
                encode_robot_state(
                    SENDER_SITE,
                    robot_seq,
                    t,
                    site.time_s,
                    position,
                    rob.velocity.tolist(),
                    rob.measured_force.tolist(),
                ),
            )
            n_down += 1
        # (3) messages reach the operator
        if down_q and down_q[0][0] <= t + _DUE_SLACK:
            arrivals = down.due(t)
        else:
            arrivals = _NOTHING
        if joined_at < 0:
            if not arrivals:
                continue
            joined_at, i = g, 0
        op.receive(arrivals)
        # (4) the operator
        data = op.tick(i, t)
        if data is not None:
            send_up(t, data)
        # record the site's side
        pen = 0.0
        contact = rob.contact_index
        if contact >= 0:
            f0, f1, f2 = rob.force.tolist()  # |f| as np.linalg.norm computes it (tested)
            pen = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2) / stiffness[contact] * 1e3
            if math.isnan(first_contact_s):
                first_contact_s = (i + 1) * dt
        record((position[0], position[1], position[2], pen, n_down))
    op.finish()
    table = np.array(site_rows, float).reshape(-1, 5)
    for j, key in enumerate(("rob_x", "rob_y", "rob_z", "pen_mm", "down")):
        S[key][:] = table[:, j]

    metrics = trial_metrics(S, cfg, first_contact_s)
    metrics["join_s"] = joined_at * dt
    metrics["site_pc_dissipated_j"] = port.pc.dissipated if port.pc is not None else 0.0
    metrics["op_pc_dissipated_j"] = op.op_pc.dissipated if op.op_pc is not None else 0.0
    metrics["lost_up"] = up.sent - up.line.counters["delivered"]
    metrics["lost_down"] = down.sent - down.line.counters["delivered"]
    wall = time.perf_counter() - wall0
    return TrialResult(cfg, metrics, S if cfg.record else {}, wall)


def trial_metrics(S: dict[str, np.ndarray], cfg: TrialConfig, first_contact_s: float) -> dict:
    """The results.csv row of one trial from its per-tick series.

    * ``force_rmse_n``: RMS of |F_displayed - F_true| over the ticks where either is > 0.05 N
      (contact on either side), N.
    * ``convergence_s``: mmt: first time after which the operator's model of the table
      stays within :data:`CONVERGED_SURFACE_MM` and :data:`CONVERGED_STIFFNESS` of the
      truth (NaN if never); other modes: NaN (no model).
    * ``force_rmse_converged_n``: the same RMS over the whole cycles that start after
      ``convergence_s`` (mmt; NaN if none does), or from the end of the first cycle
      (:data:`CYCLE_S`) on (direct, tdpa: nothing converges).
    * ``stable``: energy generated at the operator's device port (the lowest value of
      the passivity observer, negated) <= :data:`ENERGY_LIMIT_J`, and the 5-50 Hz force
      oscillation in the last quarter is not both above :data:`OSCILLATION_LIMIT_N` and
      twice that of the first quarter, and the displayed force never saturates 8 N.
    """
    t = S["t"]
    dt = cfg.dt
    contact = (S["f_disp"] > 0.05) | (S["f_true"] > 0.05)
    err = S["f_err"]

    def rmse(mask: np.ndarray) -> float:
        m = mask & contact
        return float(np.sqrt(np.mean(err[m] ** 2))) if np.any(m) else math.nan

    conv = math.nan
    if cfg.mode == "mmt":
        ok = (S["model_mm"] <= CONVERGED_SURFACE_MM) & (S["model_k"] <= CONVERGED_STIFFNESS)
        bad = np.nonzero(~ok)[0]
        if bad.size == 0:
            conv = float(t[0])
        elif bad[-1] + 1 < t.size:
            conv = float(t[bad[-1] + 1])
        # whole cycles only: the first cycle that starts after convergence, on
        conv_from = math.ceil(conv / CYCLE_S - 1e-9) * CYCLE_S if math.isfinite(conv) else conv
    else:
        conv_from = CYCLE_S
    energy_generated = max(0.0, -float(np.min(S["energy"])))
    q = max(1, t.size // 4)
    osc_first = _oscillation(S["f_disp"][:q], dt)
    osc_last = _oscillation(S["f_disp"][-q:], dt)
    growing = osc_last > OSCILLATION_LIMIT_N and osc_last > 2.0 * osc_first
    peak = float(np.max(S["f_disp"]))
    stable = energy_generated <= ENERGY_LIMIT_J and not growing and peak < 8.0 - 1e-9
    duration = t[-1]
    return {
        "mode": cfg.mode,
        "rtt_ms": cfg.rtt_ms,
        "trial": cfg.trial,
        "deadband": cfg.deadband,
        "stable": bool(stable),
        "force_rmse_n": rmse(np.ones_like(contact)),
        "force_rmse_converged_n": rmse(t >= conv_from) if math.isfinite(conv_from) else math.nan,
        "peak_force_n": peak,
        "peak_true_force_n": float(np.max(S["f_true"])),
        "max_penetration_mm": float(np.max(S["pen_mm"])),
        "convergence_s": conv,
        "packets_up_per_s": float(np.sum(S["up"]) / duration),
        "packets_down_per_s": float(np.sum(S["down"]) / duration),
        "energy_generated_j": energy_generated,
        "oscillation_first_n": osc_first,
        "oscillation_last_n": osc_last,
        "first_remote_contact_s": first_contact_s,
    }
