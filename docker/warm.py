"""Image build step: compile the numba kernels once into NUMBA_CACHE_DIR (Dockerfile)."""

import subprocess
import sys
import time

from protocol.scene import load_scene
from services.remote_site.site import RemoteSite
from tessellator import sphere, tessellate

t0 = time.perf_counter()
tessellate(sphere(), 0.05)
RemoteSite.from_scene(load_scene("scenes/demo.yaml"), seed=0)
subprocess.run(
    [sys.executable, "-m", "mmt", "operator", "--device", "sim", "--scene", "scenes/demo.yaml",
     "--duration", "1", "--no-realtime", "--out", "/tmp/warm"],
    check=True,
)  # fmt: skip
print(f"numba kernels compiled and cached in {time.perf_counter() - t0:.0f} s")
