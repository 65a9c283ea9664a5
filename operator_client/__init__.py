"""The operator's half of the testbed: a local 1 kHz haptic model on meshes.

CHAI3D-like small concepts, one module each:

* :mod:`.world` - objects: mesh (+ AABB tree) in metres, rigid pose, material.
* :mod:`.collision` - numba queries on the trees: swept sphere, nearby triangles.
* :mod:`.proxy` - finger-proxy (god-object) rendering with friction and force
  shading: ``ProxyRenderer.step(device_position, dt) -> force``.
* :mod:`.blend` - model updates without force jumps.
* :mod:`.safety` - clamp, slew limit, NaN guard, watchdog, latching e-stop.
* :mod:`.devices` - device interface, simulated hand, SpaceMouse (hidapi).
* :mod:`.loop` - the haptic process: absolute-deadline pacing, metrics.
* :mod:`.records` - the records that cross the process boundary (state, commands, events).
* :mod:`.session` - :class:`HapticSession`: runs the haptic process, start to teardown.
* :mod:`.shm` - shared-memory meshes (double-buffered) and SPSC ring buffers.
* :mod:`.model_source` - local tessellation or the HTTP tessellation service.
* :mod:`.client` / :mod:`.cli` - ``mmt operator``.

Units: SI (m, N, s) everywhere in here; meshes arrive in model units and are
converted once (:mod:`protocol.units`).
"""
