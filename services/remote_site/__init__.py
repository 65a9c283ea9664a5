"""The remote site: a simulated remote environment behind ZeroMQ.

Simulation core (no clock, no sockets; deterministic for a seed):

* :mod:`.frames` - similarity transforms (local surface units -> site metres).
* :mod:`.contact` - signed distance to a certified fine mesh (numba AABB tree).
* :mod:`.world` - the true objects, fixed or free (planar rigid bodies).
* :mod:`.perception` - what the site believes: seeded pose/scale/stiffness errors,
  control-point noise, discovery times.
* :mod:`.robot` - the tool tip: PD with force and speed limits, spring-damper
  contact, Coulomb friction, measured readings.
* :mod:`.estimation` - stiffness RLS, pose/scale fit, the correction deadband.
* :mod:`.site` - :class:`RemoteSite`, all of the above stepped together.

Real-time wrapper: :mod:`.server` (``mmt serve remote-site``).
"""
