"""Network services of the testbed, each started by ``mmt serve NAME``.

* :mod:`services.tessellation` - HTTP tessellation service (FastAPI + uvicorn):
  NURBS surface in, certified triangle mesh out, bounded and cached.
* remote site - the remote robot's model-correction publisher (``mmt serve remote``, to come).
* link emulator - delay, jitter and loss between operator and remote site
  (``mmt serve link``, to come).

Every service binds to 127.0.0.1 unless told otherwise, bounds what it reads
from the network, and answers bad input with a one-line error naming the field.
"""
