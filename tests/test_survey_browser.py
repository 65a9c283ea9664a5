"""``mmt survey`` end to end in headless Chromium: page, consent, sim device, ratings, CSV.

Needs Debian's ``chromium`` (``apt-get install chromium``; ``.ci/run`` installs it)
and the ``playwright`` package (test extra); skipped otherwise. Playwright drives
the system browser (its own browser download is not used).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from operator_client.survey.results import read_rows
from tessellator import sphere, tessellate

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
LAUNCH_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
URL = re.compile(r"survey: open (http://127\.0\.0\.1:\d+/)")


def have_browser() -> bool:
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return False
    return os.path.exists(CHROMIUM)


browser_only = pytest.mark.skipif(
    not have_browser(), reason="needs Debian's chromium and the playwright package"
)


def test_scene_view_serves_its_page_on_localhost():
    from operator_client.viewer.scene_view import SceneView

    a, b = SceneView(), SceneView()
    try:
        assert a.host == "127.0.0.1" and a.port > 0 and a.port != b.port
        page = httpx.get(a.url, timeout=10)
        assert page.status_code == 200 and "viser" in page.text.lower()
        marker = a.add_marker("proxy")
        marker.move([0.01, 0.02, 0.03])
        marker.move([float("nan"), 0, 0])  # ignored
        assert list(marker.position) == [0.01, 0.02, 0.03]
        with pytest.raises(ValueError, match="vertices"):
            a.add_mesh("bad", [[0, 0]], [[0, 1, 2]])
    finally:
        a.close()
        b.close()


class Survey:
    """``mmt survey`` in a subprocess; its page URL read from stdout."""

    def __init__(self, tmp: Path, participant: str, *extra: str) -> None:
        self.results = tmp / "results.csv"
        self.out = open(tmp / f"{participant}.out", "w+")
        self.err = open(tmp / f"{participant}.err", "w+")
        cmd = [
            sys.executable,
            "-m",
            "mmt.cli",
            "survey",
            "--device",
            "sim",
            "--participant",
            participant,
            "--results",
            str(self.results),
            "--shapes",
            "sphere",
            "--eps",
            "0.5",
            "0.05",
            "0.005",
            "--no-realtime",
            "--linger",
            "0.5",
            *extra,
        ]
        self.proc = subprocess.Popen(cmd, stdout=self.out, stderr=self.err, text=True)

    def url(self, timeout: float = 180) -> str:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.out.seek(0)
            m = URL.search(self.out.read())
            if m:
                return m.group(1)
            if self.proc.poll() is not None:
                break
            time.sleep(0.2)
        self.err.seek(0)
        raise AssertionError(f"no survey URL; stderr: {self.err.read()[-2000:]}")

    def wait(self, timeout: float = 60) -> str:
        self.proc.wait(timeout=timeout)
        self.out.seek(0)
        return self.out.read()

    def stderr(self) -> str:
        self.err.seek(0)
        return self.err.read()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=20)
        self.out.close()
        self.err.close()


@pytest.fixture
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=LAUNCH_ARGS)
        try:
            yield b
        finally:
            b.close()


@browser_only
def test_survey_in_headless_chromium(tmp_path, browser):
    """Consent, a scripted rating, Stop; then the same id resumes, rates the rest, done."""
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    first = Survey(tmp_path, "T-1")
    try:
        page.goto(first.url())
        page.get_by_text("Do you agree to take part?").wait_for(timeout=60_000)
        assert "T-1" in page.content()  # the anonymous code is shown with the consent text
        page.get_by_role("button", name="I agree").click()
        page.get_by_text("Trial 1 of 3").wait_for(timeout=60_000)
        page.get_by_role("button", name="Angular").click()
        page.get_by_text("Trial 2 of 3").wait_for(timeout=60_000)
        shot = tmp_path / "survey-trial.png"
        page.screenshot(path=str(shot))
        assert shot.stat().st_size > 10_000
        print(f"screenshot: {shot}")
        page.get_by_role("button", name="Stop the survey").click()
        page.get_by_text("Your 1 answer is saved").wait_for(timeout=60_000)
        printed = first.wait()
        errors = first.stderr()
    finally:
        first.close()
    rows = read_rows(first.results)
    assert [(r.eps, r.rating) for r in rows] == [(0.5, "angular")]
    assert "haptic loop running" in errors
    m = re.search(r"haptic loop (\d+) ticks", printed)
    assert m and int(m.group(1)) > 100, printed  # the sim device ran through the loop

    again = Survey(tmp_path, "T-1")
    try:
        page.goto(again.url())
        page.get_by_role("button", name="I agree").click(timeout=60_000)
        page.get_by_text("Trial 2 of 3").wait_for(timeout=60_000)  # resumed after one answer
        page.get_by_role("button", name="Coarse").click()
        page.get_by_text("Trial 3 of 3").wait_for(timeout=60_000)
        page.get_by_role("button", name="Smooth").click()
        page.get_by_text("Thank you!").wait_for(timeout=60_000)
        page.screenshot(path=str(tmp_path / "survey-end.png"))
        again.wait()
    finally:
        again.close()
    rows = read_rows(again.results)
    # every answer, eps decreasing as the study presented them, nothing lost by stopping
    assert [(r.eps, r.rating) for r in rows] == [
        (0.5, "angular"),
        (0.05, "coarse"),
        (0.005, "smooth"),
    ]
    assert {r.participant for r in rows} == {"T-1"} and {r.device for r in rows} == {"sim"}
    assert all(r.response_s > 0 and r.missed_deadlines >= 0 for r in rows)
    assert [r.triangles for r in rows] == [
        tessellate(sphere(), e, "paper").triangles for e in (0.5, 0.05, 0.005)
    ]
