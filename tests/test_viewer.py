"""The web viewer end to end in headless Chromium: the page loads, shows the objects, and the
proxy marker moves - on a replayed recording and on a live sim session.

What is checked and how it could fail: the scene graph through viser's Python API (the
mesh nodes exist, the proxy marker sits where the state record puts it), and the pixels
the browser drew: hiding the object's mesh must change many pixels (it was drawn), and
the proxy marker's orange pixels must move right on the screen as the proxy moves along
+x. Screenshots land in ``out/screenshots/``. Skipped without Debian's chromium.
"""

from __future__ import annotations

import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from operator_client.recording import Recorder
from operator_client.records import STATE_DTYPE
from protocol.remote import TruthObject

CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
SHOTS = Path(__file__).resolve().parents[1] / "out" / "screenshots"
WIDTH, HEIGHT = 1100, 700
#: where the scene is checked: right of viser's notice (top left, with an orange bar) and the
#: axes gizmo (bottom left), left of the GUI panel (right)
SCENE = (slice(0, 640), slice(330, 760))

pytestmark = pytest.mark.skipif(
    shutil.which(CHROMIUM) is None, reason="needs Debian's chromium (apt-get install chromium)"
)


@pytest.fixture(scope="module")
def browser():
    playwright = pytest.importorskip("playwright.sync_api")
    with playwright.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


def shot(page, path: Path | None = None) -> np.ndarray:
    """(h, w, 3) uint8 RGB of the page."""
    import io

    import matplotlib.image

    data = page.screenshot(path=str(path) if path else None)
    image = matplotlib.image.imread(io.BytesIO(data), format="png")
    return (image[..., :3] * 255).astype(np.int16)


def orange_centroid(image: np.ndarray) -> tuple[float, float, int]:
    """Centre (x, y) and count of the proxy marker's orange pixels in the scene area."""
    scene = image[SCENE]
    r, g, b = scene[..., 0], scene[..., 1], scene[..., 2]
    mask = (r > 170) & (g > 50) & (g < 170) & (b < 90) & (r - b > 120)
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return float("nan"), float("nan"), 0
    return float(xs.mean()), float(ys.mean()), int(xs.size)


def wait_for(page, predicate, timeout: float = 120.0, interval: float = 0.5) -> np.ndarray:
    from playwright.sync_api import Error as PlaywrightError

    deadline = time.monotonic() + timeout
    while True:
        try:
            image = shot(page)
        except PlaywrightError:
            # "Unable to capture screenshot" happens now and then while a busy machine's
            # renderer is between frames: try again until the deadline
            if time.monotonic() > deadline:
                raise
            time.sleep(interval)
            continue
        if predicate(image) or time.monotonic() > deadline:
            return image
        time.sleep(interval)


def changed_pixels(a: np.ndarray, b: np.ndarray) -> int:
    return int(np.count_nonzero(np.abs(a[SCENE] - b[SCENE]).max(axis=2) > 40))


def sphere_mesh(radius: float = 0.0125) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    return np.asarray(m.vertices), np.asarray(m.faces)


def small_recording(path: Path, seconds: float = 4.0) -> np.ndarray:
    """A sphere at the origin; the proxy slides over it along +x, 20 mm up."""
    n = int(seconds * 1000)
    rows = np.zeros(n, STATE_DTYPE)
    t = np.arange(n) / 1000.0
    rows["tick"], rows["time_s"] = np.arange(1, n + 1), t
    x = -0.03 + 0.06 * t / seconds
    for prefix in ("", "proxy_"):
        rows[f"{prefix}x"], rows[f"{prefix}z"] = x, 0.02
    rows["fz"] = 1.0
    rows["lateness_us"] = 5.0
    v, f = sphere_mesh()
    with Recorder(path, clock="virtual", threaded=False) as rec:
        rec.set_time_origin(0.0)
        rec.record_object(
            0.0, 0, "ball", pose=(1, 0, 0, 0, 0, 0, 0), mesh=(v, f), eps=0.005, metres_per_unit=1.0
        )
        rec.record_state(rows)
        truth = TruthObject(
            id="ball", position=(0.004, 0, 0), orientation=(1, 0, 0, 0), scale_m=1.0, stiffness=800
        )
        rec.record_truth(0.0, [truth])
    return rows


def view_page(browser, url: str):
    page = browser.new_page(viewport={"width": WIDTH, "height": HEIGHT})
    page.set_default_timeout(180_000)  # screenshots wait for fonts: slow on a loaded machine
    # the scene arrives over the websocket after the page: wait_for() polls the pixels; a
    # loaded machine (the suite on 2 shared cores) may take long to load the client
    page.goto(url, wait_until="commit", timeout=180_000)
    return page


def test_replay_page_shows_the_object_and_the_proxy_moves(browser, tmp_path):
    from operator_client.session_log import session_log
    from operator_client.viewer.replay import Replay
    from operator_client.viewer.scene_view import SceneView
    from operator_client.viewer.session_view import SessionView

    rows = small_recording(tmp_path / "s.mmtrec")
    log = session_log(tmp_path / "s.mmtrec")
    view = SceneView(camera_distance_m=0.12)
    try:
        session = SessionView(view)
        replay = Replay(log, session)
        replay.toggle()  # paused: the test moves the time
        replay.seek(0.3)
        replay.step(0.0)
        # the scene graph: the mesh, its truth ghost, the proxy where the record puts it
        assert "/meshes/ball" in view.meshes and "/truth/ball" in view.meshes
        assert np.allclose(session.proxy.position, [rows["proxy_x"][300], 0, 0.02])
        # the red ghost blends into orange-ish pixels: off for the pixel checks
        view.meshes["/truth/ball"].visible = False
        page = view_page(browser, view.url)
        first = wait_for(page, lambda im: orange_centroid(im)[2] > 10)
        x0, _, count0 = orange_centroid(first)
        assert count0 > 10, "the proxy marker never appeared on the page"
        # the object is drawn: hiding its mesh changes many pixels
        view.meshes["/meshes/ball"].visible = False
        hidden = wait_for(page, lambda im: changed_pixels(first, im) > 2000, timeout=60)
        assert changed_pixels(first, hidden) > 2000, "hiding the mesh changed nothing"
        view.meshes["/meshes/ball"].visible = True
        # play to near the end: the proxy marker moves right (+x)
        replay.seek(3.7)
        replay.step(0.0)
        assert session.proxy.position[0] > 0.02
        moved = wait_for(page, lambda im: orange_centroid(im)[0] > x0 + 40, timeout=60)
        x1, _, _ = orange_centroid(moved)
        view.meshes["/truth/ball"].visible = True  # the picture shows it
        time.sleep(1.0)
        SHOTS.mkdir(parents=True, exist_ok=True)
        shot(page, SHOTS / "viewer-replay.png")
        shot(page, tmp_path / "viewer-replay.png")
        assert x1 > x0 + 40, f"the proxy marker did not move right: {x0:.0f} -> {x1:.0f} px"
        # play/pause through the button's handler, time advances with the speed
        replay.toggle()
        replay.seek(1.0)
        replay.step(0.5)
        assert replay.t == pytest.approx(1.5)
        page.close()
    finally:
        view.close()


SCENE_YAML = """
version: 1
name: viewer-test
workspace: {center: [0, 0, 0]}
objects:
  - name: ball
    shape: sphere
    scale: 0.5
    eps: 0.02
    material: {stiffness: 600, damping: 0.5}
"""


def test_live_viewer_shows_a_running_sim_session(browser, tmp_path):
    from operator_client.client import OperatorClient, RunOptions, script_target
    from operator_client.loop import LoopConfig
    from operator_client.model_source import LocalTessellation
    from operator_client.telemetry import TelemetryPublisher, TelemetrySubscriber
    from operator_client.viewer.live import run_live
    from operator_client.viewer.scene_view import SceneView
    from operator_client.viewer.session_view import SessionView
    from protocol.scene import parse_scene

    scene = parse_scene(SCENE_YAML)
    client = OperatorClient(scene, LocalTessellation(), log=lambda m: None)
    world = client.load_meshes()
    target = script_target(world, 0)
    publisher = TelemetryPublisher()
    client.observers.append(publisher)
    device = {
        "kind": "sim",
        "script": "strokes",
        "script_args": {
            "point": target["point"],
            "normal": target["normal"],
            "direction": [1.0, 0.0, 0.0],
            "length": 0.02,
        },
    }
    # long enough for a slow page load; the test stops the loop once it has seen enough
    options = RunOptions(device=device, loop=LoopConfig(duration_s=240.0, realtime=False))
    result: dict = {}

    def haptics() -> None:
        try:
            result["summary"] = client.run(options)
        except BaseException as exc:  # reported below
            result["error"] = exc

    subscriber = TelemetrySubscriber(publisher.endpoint)
    view = SceneView(camera_distance_m=0.07)
    stop = threading.Event()
    session = SessionView(view)
    drawer = threading.Thread(target=run_live, args=(subscriber, session), kwargs={"stop": stop})
    loop = threading.Thread(target=haptics)
    try:
        loop.start()
        drawer.start()
        page = view_page(browser, view.url)
        first = wait_for(
            page, lambda im: orange_centroid(im)[2] > 8 and "/meshes/ball" in view.meshes
        )
        assert "/meshes/ball" in view.meshes, "the viewer never got the scene"
        assert orange_centroid(first)[2] > 8, "the proxy marker never appeared"
        view.meshes["/meshes/ball"].visible = False
        hidden = wait_for(page, lambda im: changed_pixels(first, im) > 1500, timeout=60)
        assert changed_pixels(first, hidden) > 1500, "hiding the mesh changed nothing"
        view.meshes["/meshes/ball"].visible = True
        # the proxy strokes back and forth over the ball: its marker moves on the page
        xs = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            x, _, count = orange_centroid(shot(page))
            if count > 8:
                xs.append(x)
            if len(xs) > 3 and max(xs) - min(xs) > 25:
                break
            time.sleep(0.4)
        SHOTS.mkdir(parents=True, exist_ok=True)
        shot(page, SHOTS / "viewer-live.png")
        shot(page, tmp_path / "viewer-live.png")
        assert xs and max(xs) - min(xs) > 25, f"the proxy marker did not move: {xs}"
        live = subscriber.live
        assert live.state is not None and live.state.ticks > 100
        page.close()
    finally:
        deadline = time.monotonic() + 120  # stop the loop, also if it was still starting
        while loop.is_alive() and time.monotonic() < deadline:
            session = client.session
            if session is not None and session.ready:
                session.stop()
            loop.join(timeout=0.5)
        stop.set()
        drawer.join(timeout=10)
        subscriber.close()
        publisher.close()
        view.close()
    assert "error" not in result, result.get("error")
