"""The QA report and the served web viewer as a person sees them: headless Chromium (Debian's
`chromium` and `chromium-driver`) driven through selenium opens each page, takes a screenshot
and the tests check it is not blank and the page logged no error. Rerun's viewer first shows a
loading splash; its test waits until the episode's entities are drawn."""

from __future__ import annotations

import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from uvta.capture import review

CHROMIUM, DRIVER = shutil.which("chromium"), shutil.which("chromedriver")
pytestmark = [
    pytest.mark.skipif(
        not (CHROMIUM and DRIVER),
        reason="headless Chromium is not installed (apt-get install chromium chromium-driver)",
    ),
    pytest.mark.timeout(900),  # the archive is recorded in real time, the viewer drawn in software
]
FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--window-size=1280,900",
)


@pytest.fixture(scope="module")
def browser(tmp_path_factory: pytest.TempPathFactory) -> Iterator[object]:
    """A headless Chromium with a fresh profile, its console log kept."""
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed")
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in FLAGS:
        opts.add_argument(flag)
    opts.add_argument(f"--user-data-dir={tmp_path_factory.mktemp('chromium-profile')}")
    opts.set_capability("goog:loggingPrefs", {"browser": "WARNING"})  # Rerun logs much at DEBUG
    driver = webdriver.Chrome(service=Service(DRIVER), options=opts)
    driver.set_page_load_timeout(60)
    yield driver
    driver.quit()


def _screenshot(driver, path: Path) -> np.ndarray:
    assert driver.save_screenshot(str(path))
    img = cv2.imread(str(path))
    assert img is not None
    return img


def _not_blank(img: np.ndarray) -> None:
    colours = len(np.unique(img.reshape(-1, 3)[::7], axis=0))
    assert img.std() > 10 and colours > 50, (img.std(), colours)


# Rerun's served viewer asks the internet for a web font, its examples list, the latest release
# and its usage analytics, and does without them; on a machine without a network each such
# request fails to resolve, and each fetch() of them also logs "Failed to fetch". Those are
# not the page's errors; anything else, and anything from the viewer's own origin, counts.
_INTERNET = re.compile(
    r"^https://(fonts\.googleapis\.com|fonts\.gstatic\.com|app\.rerun\.io|tel\.rerun\.io"
    r"|api\.github\.com)/\S* - Failed to load resource: "
    r"net::ERR_(NAME_NOT_RESOLVED|INTERNET_DISCONNECTED)"
)
_FETCH_FAILED = re.compile(r"^\S+/re_viewer\.js \d+:\d+ TypeError: Failed to fetch")


def _errors(driver) -> list[dict]:
    severe = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
    offline = [e for e in severe if e["source"] == "network" and _INTERNET.match(e["message"])]
    fetches = sum("fonts." not in e["message"] for e in offline)  # the font is a <link>
    out = []
    for e in severe:
        if e in offline:
            continue
        if fetches and _FETCH_FAILED.match(e["message"]):
            fetches -= 1
            continue
        out.append(e)
    return out


def _images_loaded(driver) -> bool:
    return driver.execute_script(
        "return [...document.images].every(i => i.complete && i.naturalWidth > 0)"
    )


@pytest.fixture(scope="module")
def report(report_archive: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("rep")
    assert review.main([str(report_archive["root"]), "--report", str(out)]) == 0
    return out


def test_the_report_index_shows_and_sorts(browser, report: Path, tmp_path: Path) -> None:
    browser.get((report / "index.html").as_uri())
    _not_blank(_screenshot(browser, tmp_path / "index.png"))
    assert _errors(browser) == []
    rows = browser.find_elements("css selector", "#episodes tbody tr")
    assert len(rows) == 5  # a damaged and an unfinished episode get a row that says so
    flags = {r.find_elements("tag name", "td")[8].text for r in rows}
    assert {"DAMAGED", "UNREADABLE"} <= flags
    header = browser.find_elements("css selector", "#episodes th")[4]  # duration (s)
    for _ in range(2):  # ascending, then descending
        header.click()
        shown = [
            r.find_elements("tag name", "td")[4].text
            for r in browser.find_elements("css selector", "#episodes tbody tr")
        ]
        nums = [float(x) for x in shown if x != "-"]
        assert len(nums) >= 3 and nums in (sorted(nums), sorted(nums, reverse=True)), shown
    assert header.get_attribute("data-up") == "0" and nums == sorted(nums, reverse=True)


def test_an_episode_page_shows_every_plot(browser, report: Path, tmp_path: Path) -> None:
    browser.get((report / "index.html").as_uri())
    link = browser.find_element("partial link text", "demo")
    link.click()
    assert "milestones" in browser.page_source
    assert _images_loaded(browser)
    _not_blank(_screenshot(browser, tmp_path / "episode.png"))
    for plot in ("rates", "timeline", "clock", "touch", "joints", "milestones"):
        size = browser.find_element("id", plot).size
        assert size["width"] > 400 and size["height"] > 100, (plot, size)
    assert _errors(browser) == []


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _drawn(img: np.ndarray) -> float:
    """Share of saturated pixels: Rerun's interface is grey; the episode's camera image,
    heat map and coloured series are what colour it."""
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    return float(((hsv[..., 1] > 80) & (hsv[..., 2] > 60)).mean())


def test_the_served_viewer_draws_the_episode(
    browser, report_archive: dict[str, Path], tmp_path: Path
) -> None:
    port = _free_port()
    cmd = [
        sys.executable,
        "-m",
        "uvta.capture.review",
        str(report_archive["human"]),
        "--web",
        "--port",
        str(port),
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        m = re.search(rf"open (http://127\.0\.0\.1:{port}/\S+)", line)
        assert m, line + (proc.stderr.read() if proc.poll() is not None else "")
        browser.get(m.group(1))
        first = _screenshot(browser, tmp_path / "splash.png")
        # software rendering on a busy machine: minutes, not seconds
        deadline, share = time.monotonic() + 300, 0.0
        while time.monotonic() < deadline:
            time.sleep(2)
            img = _screenshot(browser, tmp_path / "viewer.png")
            share = _drawn(img)
            if share > 0.02:
                break
        assert share > 0.02, f"only the splash after 300 s ({_drawn(first):.4f} -> {share:.4f})"
        _not_blank(img)
        assert _errors(browser) == []
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    finally:
        proc.kill()
        proc.wait()
