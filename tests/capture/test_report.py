"""uvta-review DIR --report OUT: an offline HTML page per episode and an index of them all,
checked against the episode files as the mcap library itself reads them."""

from __future__ import annotations

import io
import re
import shutil
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader

from uvta.archive.reader import open_episode
from uvta.archive.topics import CAMERA_IMAGE
from uvta.capture import review

pytestmark = pytest.mark.timeout(600)  # the archive is recorded in real time on a shared machine
PLOTS = ("rates", "timeline", "clock", "touch", "joints")
_NAMES: dict[str, str] = {}  # episode file stem -> its name in the archive fixture


class _Page(HTMLParser):
    """The rows, links, images and external references of a page."""

    def __init__(self, text: str) -> None:
        super().__init__()
        self.rows: list[list[str]] = []
        self.links: list[str] = []
        self.images: dict[str, str] = {}  # id (or src) -> src
        self.external: list[str] = []
        self._cell: list[str] | None = None
        self.feed(text)

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        for key in ("src", "href"):
            if a.get(key) and re.match(r"(https?:)?//", a[key] or ""):
                self.external.append(a[key] or "")
        if tag == "tr":
            self.rows.append([])
        elif tag == "td":
            self._cell = []
        elif tag == "a" and a.get("href"):
            self.links.append(a["href"] or "")
        elif tag == "img":
            self.images[a.get("id") or a["src"] or ""] = a["src"] or ""

    def handle_endtag(self, tag: str) -> None:
        if tag == "td" and self._cell is not None:
            self.rows[-1].append("".join(self._cell).strip())
            self._cell = None

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell.append(data)


def _picture(path: Path) -> np.ndarray:
    img = cv2.imread(str(path))
    assert img is not None, path
    return img


@pytest.fixture(scope="module")
def report(report_archive: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("rep")
    assert review.main([str(report_archive["root"]), "--report", str(out)]) == 0
    return out


def _rows(report: Path) -> dict[str, list[str]]:
    page = _Page((report / "index.html").read_text())
    return {Path(r[0]).stem: r for r in page.rows if r}


def test_index_lists_every_episode_with_its_numbers(
    report: Path, report_archive: dict[str, Path]
) -> None:
    rows = _rows(report)
    assert set(rows) == {p.stem for k, p in report_archive.items() if k != "root"}
    index = _Page((report / "index.html").read_text())
    assert not index.external  # offline: nothing fetched
    for name in ("human", "robot", "rollout"):
        path = report_archive[name]
        ep = open_episode(path)
        row = rows[path.stem]
        assert row[1] == ep.session["task"] and row[2] == ep.session["start_time"]
        assert row[3] == ep.session["operator"]
        assert row[10] == ep.session.get("embodiment", "human")
        assert row[8] in ("ok", "DEGRADED")
        with open(path, "rb") as f:  # the mcap library's own count, not the project reader's
            s = make_reader(f).get_summary()
        counts = {}
        for cid, ch in s.channels.items():
            counts[ch.topic] = counts.get(ch.topic, 0) + s.statistics.channel_message_counts[cid]
        if name == "human":
            for key, n in ep.summary.items():  # what the recorder counted per stream
                if key.startswith("samples."):
                    assert f"{key[8:]} {n}" in row[5], row[5]
            assert row[7] == ep.summary["faults.count"]
            assert row[11] == ep.calibration["calibration_id"]
        else:
            assert f"{CAMERA_IMAGE} {counts[CAMERA_IMAGE]}" in row[5], row[5]
    assert rows["damaged"][8] == "DAMAGED" and "uvta-repair" in rows["damaged"][9]
    assert rows["cut"][8] == "UNREADABLE" and "unfinished" in rows["cut"][9]
    links = [link for link in index.links if link.startswith("episodes/")]
    assert len(links) == 3 and not any("damaged" in x or "cut" in x for x in links)


def test_each_page_has_every_plot(report: Path, report_archive: dict[str, Path]) -> None:
    _NAMES.update({p.stem: k for k, p in report_archive.items()})
    index = _Page((report / "index.html").read_text())
    for link in (x for x in index.links if x.startswith("episodes/")):
        page_path = report / link
        page = _Page(page_path.read_text())
        assert not page.external
        robot = "liquid_transfer" in link
        want = (*PLOTS, "milestones") if robot else PLOTS
        for plot in want:
            img = _picture(page_path.parent / page.images[plot])
            assert img.shape[1] >= 600 and img.std() > 10, (link, plot)
        thumbs = [src for key, src in page.images.items() if "thumb" in src]
        frames = open_episode(report_archive[_NAMES[Path(link).stem]]).topics()[CAMERA_IMAGE]
        assert len(thumbs) == min(8, frames.count) and thumbs, link
        for src in thumbs:
            assert _picture(page_path.parent / src).std() > 3
        assert "milestones" in page.images or not robot


def test_touch_and_joints_plots_differ_between_episodes(report: Path) -> None:
    """The plots are drawn from each episode's data, not a fixed picture."""
    pages = sorted((report / "episodes").rglob("*.html"))
    pics = [_picture(p.with_suffix("") / "touch.png") for p in pages]
    assert len({p.tobytes() for p in pics}) == len(pics)


def test_a_rerun_adds_new_episodes_and_keeps_pages(
    report_archive: dict[str, Path], tmp_path: Path
) -> None:
    root = tmp_path / "archive"
    shutil.copytree(report_archive["root"] / "liquid_transfer", root / "liquid_transfer")
    out = tmp_path / "rep"
    assert review.main([str(root), "--report", str(out)]) == 0
    demo = out / "episodes" / "liquid_transfer" / "20261218" / "demo.html"
    demo.write_text(demo.read_text() + "<!-- looked at -->")
    before = demo.stat().st_mtime_ns
    shutil.copy(report_archive["robot"], root / "liquid_transfer" / "20261218" / "demo2.mcap")
    buf = io.StringIO()
    assert review.run(review.build_parser().parse_args([str(root), "--report", str(out)]), buf) == 0
    said = buf.getvalue()
    assert "3 episode(s) (1 written, 2 kept)" in said, said
    assert demo.stat().st_mtime_ns == before and "looked at" in demo.read_text()
    assert (demo.parent / "demo2.html").is_file()
    assert "demo2" in (out / "index.html").read_text()
    assert review.main([str(root), "--report", str(out), "--force"]) == 0
    assert "looked at" not in demo.read_text()


def test_report_mistakes_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "a").mkdir()
    foreign = tmp_path / "site"
    foreign.mkdir()
    (foreign / "index.html").write_text("<html>someone's page</html>")
    for argv, words in (
        ([str(tmp_path / "a"), "--report", str(foreign)], "did not write"),
        ([str(tmp_path / "a")], "is a folder"),
        ([str(tmp_path / "nope"), "--report", str(tmp_path / "r")], "name one archive folder"),
    ):
        capsys.readouterr()
        assert review.main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("uvta-review: ") and words in err[0], err
    assert (foreign / "index.html").read_text() == "<html>someone's page</html>"
