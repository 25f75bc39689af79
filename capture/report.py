"""`uvta-review DIR --report OUT`: a static, offline HTML site for checking episodes by eye.

`OUT/index.html` lists every episode under DIR (the columns of `uvta-review --summary` and
more, sortable by clicking a header); each readable episode links to a page of its own under
`OUT/episodes/` with its plots (`uvta.capture.report_plots`) and camera thumbnails. Nothing
is fetched from the network: the pages are plain HTML, inline CSS and JS, and PNG/JPEG files.
A page already written is kept (re-running adds new episodes) unless `force` is given.
"""

from __future__ import annotations

import contextlib
import html
import os
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from enum import Enum
from functools import partial
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np

from uvta.archive.layout import find_episodes
from uvta.archive.reader import ArchiveError, Episode, open_episode
from uvta.capture import report_plots as plots
from uvta.capture.episode_table import HEADER, damage_line, summary_row
from uvta.capture.report_data import EpisodeData, gather
from uvta.html_page import GENERATOR, html_page

THUMB_WIDTH = 200
_COLUMNS = [
    "episode",
    "task",
    "start",
    "operator",
    "duration (s)",
    "samples per stream",
    "drops",
    "fault windows",
    "flag",
    "why",
    "embodiment",
    "calibration",
]


class PageState(Enum):
    """What the report did with one episode."""

    WRITTEN = "written"
    KEPT = "kept"  # a page from an earlier run, not rewritten without --force
    DAMAGED = "damaged"  # a row that says why, no page
    UNREADABLE = "unreadable"


class ReportError(Exception):
    """OUT cannot be used for the report: one line saying why and what to do."""


@dataclass
class ReportResult:
    """What one run of the report did."""

    index: Path
    states: dict[Path, PageState] = field(default_factory=dict)

    def count(self, state: PageState) -> int:
        """Episodes that ended in `state`."""
        return sum(s is state for s in self.states.values())


def _e(text: object) -> str:
    return html.escape(str(text))


def _write(path: Path, text: str) -> None:
    """Write through a temporary file, so a page is never left half written."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def _samples(ep: Episode) -> dict[str, int]:
    counts = {k[8:]: int(v) for k, v in ep.summary.items() if k.startswith("samples.")}
    return counts or {t: i.count for t, i in ep.topics().items() if t != "/diagnostics"}


def _row(
    path: Path,
    root: Path,
    link: str | None,
    state: PageState,
    ep: Episode | None,
    damage: str | None,
) -> str:
    base = dict(zip([*HEADER, "size", "problems"], summary_row(path, damage), strict=False))
    flag, why = base["flag"], base.get("problems", "")
    if state is PageState.DAMAGED and flag != "DAMAGED":
        flag = "DAMAGED"
    s = ep.session if ep is not None else {}
    faults = ep.summary.get("faults.count", "-") if ep is not None and ep.summary else "-"
    duration = base["duration"].removesuffix(" s")
    samples = "<br>".join(_e(f"{k} {n}") for k, n in sorted(_samples(ep).items())) if ep else "-"
    name = _e(path.relative_to(root) if path != root else path.name)
    cells = [
        f'<a href="{link}">{name}</a>' if link else name,
        _e(base["task"]),
        _e(s.get("start_time", "-")),
        _e(s.get("operator", "-")),
        _e(duration),
        samples,
        _e(base["drops"]),
        _e(faults),
        f"<b>{_e(flag)}</b>",
        "<br>".join(_e(w) for w in why.split(" | ")),  # one line per problem
        _e(s.get("embodiment", "human") if ep is not None else "-"),
        _e(base["calibration"]),
    ]
    cls = {"DEGRADED": "degraded", "DAMAGED": "damaged", "UNREADABLE": "damaged"}.get(flag, "")
    css = {5: ' class="samples"', 9: ' class="why"'}
    tds = "".join(f"<td{css.get(i, '')}>{c}</td>" for i, c in enumerate(cells))
    return f'<tr class="{cls}">{tds}</tr>'


_SCALES = (cv2.IMREAD_REDUCED_COLOR_4, cv2.IMREAD_REDUCED_COLOR_2, cv2.IMREAD_COLOR)


def _decode_small(jpeg: bytes, first: int) -> tuple[np.ndarray | None, int]:
    """The frame decoded at the smallest JPEG scale, from `_SCALES[first]` on, still at least
    THUMB_WIDTH wide (a reduced decode skips most of the work), and that scale's index for
    the next frame of the same camera; None where it does not decode."""
    buf = np.frombuffer(jpeg, np.uint8)
    for k in range(first, len(_SCALES)):
        img = cv2.imdecode(buf, _SCALES[k])
        if img is None or img.shape[1] >= THUMB_WIDTH:
            return img, k
    return img, len(_SCALES) - 1


def _thumbnails(data: EpisodeData, folder: Path) -> str:
    figs = []
    scale = 0
    for i, (t_s, jpeg) in enumerate(data.thumbnails):
        t = round(t_s, 2) + 0.0  # no "-0.00 s" for a frame captured a hair before the start
        img, scale = _decode_small(jpeg, scale)
        if img is None:
            figs.append(f"<figure>undecodable frame<figcaption>{t:.2f} s</figcaption></figure>")
            continue
        h = round(img.shape[0] * THUMB_WIDTH / img.shape[1])
        small = cv2.resize(img, (THUMB_WIDTH, h), interpolation=cv2.INTER_AREA)
        name = f"thumb{i}.jpg"
        cv2.imwrite(str(folder / name), small, [cv2.IMWRITE_JPEG_QUALITY, 80])
        figs.append(
            f'<figure><img src="{folder.name}/{name}" alt="camera at {t:.2f} s" '
            f'width="{THUMB_WIDTH}"><figcaption>{t:.2f} s</figcaption></figure>'
        )
    return "".join(figs) or "<p>no camera frames in this episode</p>"


def write_episode_page(ep: Episode, page: Path, up: str) -> None:
    """The episode's page at `page` and its pictures in the folder beside it (one pass over
    its messages; raises ArchiveError where it is damaged)."""
    data = gather(ep)
    folder = page.with_suffix("")
    folder.mkdir(parents=True, exist_ok=True)
    task = ep.session.get("task", "?")
    sections: list[tuple[str, str]] = []
    for title, draw in (
        ("Stream rates over time", plots.rates),
        ("Drops and fault windows", plots.timeline),
        ("Clock fit", plots.clock),
        ("Touch per finger", plots.touch),
        ("Joints", plots.joints),
    ):
        name = draw(data, folder / f"{draw.__name__}.png")
        sections.append(
            (
                title,
                f'<img class="plot" id="{draw.__name__}" '
                f'src="{folder.name}/{name}" alt="{_e(title)}">',
            )
        )
    sections.append(("Camera", _thumbnails(data, folder)))
    if data.milestones is not None:
        name = plots.milestones(data, task, folder / "milestones.png")
        sections.append(
            (
                "Milestones",
                f'<img class="plot" id="milestones" src="{folder.name}/{name}" alt="milestones">',
            )
        )
    meta = {**ep.session, **{f"summary.{k}": v for k, v in ep.summary.items() if k != "faults"}}
    meta.pop("rig", None)
    rows = "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in sorted(meta.items()))
    faults = "".join(
        f"<li>{_e(f.stream)} ({_e(f.kind)}): {f.start_s:+.2f} s to {f.end_s:+.2f} s"
        f"{f', {f.lost} lost' if f.lost else ''}{f' - {_e(f.text)}' if f.text else ''}</li>"
        for f in data.faults
    )
    body = (
        f"<p>{_e(ep.path.name)}</p><table>{rows}</table>"
        f"<h2>Fault windows</h2><ul>{faults or '<li>none</li>'}</ul>"
        + "".join(f"<h2>{_e(t)}</h2>{h}" for t, h in sections)
    )
    _write(page, html_page(f"{task} {ep.session.get('episode_id', ep.path.stem)}", body, up))


def _check_out(out: Path, force: bool) -> None:
    if out.exists() and not out.is_dir():
        raise ReportError(f"--report {out}: is a file; name a folder for the report")
    index = out / "index.html"
    if index.is_file() and not force and GENERATOR not in index.read_text(errors="replace"):
        raise ReportError(
            f"--report {out}: holds an index.html this report did not write; "
            "name another folder or add --force"
        )
    try:
        (out / "episodes").mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ReportError(
            f"--report {out}: cannot write there ({e.strerror}); choose a writable folder"
        ) from None


def _episode(path: Path, root: Path, out: Path, force: bool) -> tuple[PageState, str, str]:
    """One episode's page (unless kept) and index row: (state, row, what to say)."""
    rel = path.relative_to(root) if path != root else Path(path.name)
    page = out / "episodes" / rel.with_suffix(".html")
    link: str | None = f"episodes/{rel.with_suffix('.html').as_posix()}"
    damage: str | None = None  # unknown until every message has been read
    try:
        ep: Episode | None = open_episode(path)
    except ArchiveError:
        ep, state, link = None, PageState.UNREADABLE, None
    else:
        if page.exists() and not force:
            state = PageState.KEPT
        else:
            page.parent.mkdir(parents=True, exist_ok=True)
            try:
                write_episode_page(ep, page, "../" * len(rel.parts))
                state, damage = PageState.WRITTEN, ""
            except ArchiveError as e:
                state, link, damage = PageState.DAMAGED, None, damage_line(e)
    said = f"{path}: {state.value}" + (f" -> {page}" if link else "")
    return state, _row(path, root, link, state, ep, damage), said


def write_report(
    root: Path,
    out: Path,
    force: bool = False,
    say: Callable[[str], None] = lambda _: None,
    workers: int | None = None,
) -> ReportResult:
    """Pages for every episode under `root` not yet in `out` (all with `force`), and the index;
    episodes are drawn `workers` at a time (default: one per core)."""
    _check_out(out, force)
    result = ReportResult(out / "index.html")
    paths = find_episodes(root)
    workers = min(workers or os.cpu_count() or 1, len(paths))
    rows = []
    with contextlib.ExitStack() as stack:
        if workers > 1:  # forked: matplotlib and the reader are already imported
            pool = stack.enter_context(ProcessPoolExecutor(workers, get_context("fork")))
            done = pool.map(partial(_episode, root=root, out=out, force=force), paths)
        else:
            done = map(partial(_episode, root=root, out=out, force=force), paths)
        for path, (state, row, said) in zip(paths, done, strict=True):
            result.states[path] = state
            rows.append(row)
            say(said)
    head = "".join(f"<th>{_e(c)}</th>" for c in _COLUMNS)
    body = (
        f"<p>{len(rows)} episode(s) under {_e(root)}; click a column to sort. "
        f"Yellow: degraded, red: damaged or unfinished (run uvta-repair on it).</p>"
        f'<table id="episodes"><thead><tr>{head}</tr></thead><tbody>{"".join(rows)}'
        f"</tbody></table>"
    )
    _write(result.index, html_page("Episodes", body))
    return result
