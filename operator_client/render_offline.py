"""Offline haptic rendering: a recorded device trajectory in, the loop's forces out.

``mmt render --scene SCENE.yaml --trajectory IN.csv -o OUT.csv`` and
:func:`render_trajectory` run the *same* tick as the haptic loop
(:meth:`operator_client.loop.HapticLoop.tick`: renderer with model updates,
passivity controller at the device port, safety stage) on a replay device
that reports the trajectory's positions (no velocity, like a real device), in
virtual time: no clock is read, so the output is bit-for-bit deterministic.
The device does not move under the force (the trajectory is what the hand
did); that is what experiments, replays and renderer checks need.

``IN.csv``: header ``t,x,y,z`` (further columns ignored), one row per tick,
seconds and device-frame metres; ``t`` must increase by a constant step
(within 1 %), which sets the rate (at most ``MAX_RATE_HZ``).

``OUT.csv`` columns (:data:`OUTPUT_COLUMNS`): ``t,x,y,z`` as given; ``fx,fy,fz``
the force sent to the device (N, after passivity and safety); ``px,py,pz`` the
proxy centre (m); ``contact`` 0/1; ``rfx,rfy,rfz`` the renderer's own force
before passivity and safety (N); ``flags`` the safety FLAG_* bits (and
FLAG_PASSIVITY when the passivity controller changed the force);
``dissipated_j`` the energy the passivity controller has dissipated so far (J).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from operator_client.blend import ModelUpdater
from operator_client.devices.base import DeviceState, HapticDevice
from operator_client.loop import MAX_RATE_HZ, HapticLoop, LoopConfig
from operator_client.proxy import IO_ACTIVE, IO_PROXY, ProxyRenderer
from operator_client.safety import FLAG_PASSIVITY, SafetyConfig, SafetyFilter
from operator_client.world import World
from protocol.errors import UsageError, UserError

OUTPUT_COLUMNS = (
    "t",
    "x",
    "y",
    "z",
    "fx",
    "fy",
    "fz",
    "px",
    "py",
    "pz",
    "contact",
    "rfx",
    "rfy",
    "rfz",
    "flags",
    "dissipated_j",
)
#: Largest trajectory accepted (rows): one hour at 1 kHz.
MAX_ROWS = 3_600_000


class ReplayDevice(HapticDevice):
    """A device that reports recorded positions, one per :meth:`read` (then holds the
    last); forces are recorded, not acted on."""

    name = "replay"
    max_force = 8.0

    def __init__(self, positions: np.ndarray, dt: float) -> None:
        self.positions = np.ascontiguousarray(positions, np.float64).reshape(-1, 3)
        self.dt = dt
        self.i = 0
        self.force = np.zeros(3)

    def read(self) -> DeviceState:
        i = min(self.i, self.positions.shape[0] - 1)
        self.i += 1
        return DeviceState(self.positions[i].copy(), None, 0, self.i * self.dt, True)

    def set_force(self, force: np.ndarray) -> None:
        self.force[:] = force


def read_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """``(t (n,) s, positions (n, 3) m)`` of a ``t,x,y,z`` CSV; a bad file raises
    :class:`protocol.errors.UserError` naming the problem."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"--trajectory: file not found: {path}")
    with path.open(encoding="utf-8") as fh:
        header = [h.strip() for h in fh.readline().strip().split(",")]
        if header[:4] != ["t", "x", "y", "z"]:
            raise UserError(f"--trajectory: header must start with t,x,y,z, got {header[:4]}")
        try:
            data = np.loadtxt(fh, delimiter=",", ndmin=2, max_rows=MAX_ROWS + 1)
        except ValueError as exc:
            raise UserError(f"--trajectory: not numbers: {exc}") from None
    if data.shape[0] < 2:
        raise UserError("--trajectory: needs at least 2 rows")
    if data.shape[0] > MAX_ROWS:
        raise UserError(f"--trajectory: at most {MAX_ROWS} rows")
    if data.shape[1] < 4:
        raise UserError("--trajectory: every row needs t,x,y,z")
    return check_trajectory(data[:, 0], data[:, 1:4])


def check_trajectory(times: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validated ``(times (n,), positions (n, 3))``: finite, a constant step within 1 %."""
    t = np.ascontiguousarray(times, np.float64).reshape(-1)
    p = np.ascontiguousarray(positions, np.float64).reshape(-1, 3)
    if t.shape[0] != p.shape[0] or t.shape[0] < 2:
        raise UserError("trajectory: times and positions need the same length >= 2")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
        raise UserError("trajectory: t, x, y, z must be finite")
    if np.abs(p).max() > 1.0:
        raise UserError("trajectory: positions are device-frame metres; |x|, |y|, |z| <= 1 m")
    steps = np.diff(t)
    dt = float(np.median(steps))
    if not dt > 0 or np.abs(steps - dt).max() > 0.01 * dt:
        raise UserError("trajectory: t must increase by a constant step (one row per tick)")
    if 1.0 / dt > MAX_RATE_HZ:
        raise UserError(f"trajectory: at most {MAX_RATE_HZ:g} rows per second")
    return t, p


def render_trajectory(
    world: World,
    times: np.ndarray,
    positions: np.ndarray,
    radius: float = 0.001,
    *,
    passivity: bool = True,
    safety: SafetyConfig | None = None,
    progress: bool = False,
) -> np.ndarray:
    """Render a trajectory through the haptic loop's tick (see module docstring).

    times : (n,) s, a constant step; positions : (n, 3) device-frame m
    Returns (n, len(OUTPUT_COLUMNS)) float64, the columns of :data:`OUTPUT_COLUMNS`.
    """
    t, p = check_trajectory(times, positions)
    dt = float(np.median(np.diff(t)))
    device = ReplayDevice(p, dt)
    renderer = ProxyRenderer(world, radius)
    renderer.reset(p[0])
    loop = HapticLoop(
        device,
        ModelUpdater(renderer),
        SafetyFilter(safety),
        LoopConfig(rate_hz=1.0 / dt, realtime=False, passivity=passivity),
    )
    n = t.shape[0]
    out = np.empty((n, len(OUTPUT_COLUMNS)))
    io = renderer.io
    raw = loop.updater.output
    report = max(1, n // 10)
    for i in range(n):
        force = loop.tick()
        row = out[i]
        row[0] = t[i]
        row[1:4] = p[i]
        row[4:7] = force
        row[7:10] = io[IO_PROXY : IO_PROXY + 3]
        row[10] = 1.0 if io[IO_ACTIVE] > 0 else 0.0
        row[11:14] = raw
        row[14] = loop.safety.flags | (FLAG_PASSIVITY if loop.passivity.alpha > 0.0 else 0)
        row[15] = loop.passivity.dissipated
        if progress and (i + 1) % report == 0:
            print(f"render: {i + 1}/{n} ticks", file=sys.stderr, flush=True)
    return out


def write_output(path: str | Path, rows: np.ndarray) -> None:
    """``OUT.csv`` with the :data:`OUTPUT_COLUMNS` header (contact and flags as integers)."""
    path = Path(path)
    with path.open("w", encoding="utf-8") as fh:
        fh.write(",".join(OUTPUT_COLUMNS) + "\n")
        for row in rows:
            cells = [repr(float(v)) for v in row]
            cells[10] = str(int(row[10]))
            cells[14] = str(int(row[14]))
            fh.write(",".join(cells) + "\n")


def read_output(path: str | Path) -> dict[str, np.ndarray]:
    """The columns of an ``OUT.csv`` by name."""
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    with Path(path).open(encoding="utf-8") as fh:
        names = fh.readline().strip().split(",")
    return {name: data[:, i] for i, name in enumerate(names)}


def cmd_render(args: argparse.Namespace) -> int:
    from operator_client.client import OperatorClient
    from operator_client.model_source import ModelSourceError, make_source
    from protocol.scene import load_scene

    times, positions = read_trajectory(args.trajectory)
    out = Path(args.output)
    if not out.parent.is_dir():
        raise UsageError(f"-o: directory not found: {out.parent}")
    scene = load_scene(args.scene)
    try:
        world = OperatorClient(scene, make_source(args.tessellator)).load_meshes()
    except ModelSourceError as exc:
        raise UsageError(str(exc)) from None
    rows = render_trajectory(
        world,
        times,
        positions,
        scene.tool.radius_m,
        passivity=not args.no_passivity,
        progress=True,
    )
    write_output(out, rows)
    contact = rows[:, 10] > 0
    fmax = float(np.sqrt((rows[:, 4:7] ** 2).sum(axis=1)).max())
    print(
        f"render: {rows.shape[0]} ticks at {1.0 / (times[1] - times[0]):.0f} Hz, contact "
        f"{100 * contact.mean():.1f} %, |F|max {fmax:.3f} N, passivity dissipated "
        f"{rows[-1, 15]:.4g} J -> {out}"
    )
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "render",
        help="offline haptic rendering: a t,x,y,z trajectory CSV through the loop's tick",
        description="Render a recorded device trajectory (t,x,y,z CSV, one row per tick, "
        "device-frame metres) on a scene with the haptic loop's renderer, passivity "
        "controller and safety stage, in virtual time (deterministic); writes "
        + ",".join(OUTPUT_COLUMNS)
        + ".",
    )
    p.add_argument("--scene", required=True, help="scene file (YAML, protocol/scene.py)")
    p.add_argument("--trajectory", required=True, metavar="IN.csv", help="t,x,y,z per tick")
    p.add_argument("-o", "--output", required=True, metavar="OUT.csv", help="output CSV")
    p.add_argument(
        "--tessellator",
        metavar="URL",
        help="tessellation service URL (default: tessellate here)",
    )
    p.add_argument(
        "--no-passivity", action="store_true", help="switch the passivity controller off"
    )
    p.set_defaults(func=cmd_render)
