"""Offline HTML pages of the QA reports (episodes, calibrations): one look, inline style and
script, nothing fetched from the network."""

from __future__ import annotations

import html

GENERATOR = "uvta report"  # the marker that says a page is one of ours (safe to rewrite)
_CSS = """body{font-family:sans-serif;margin:1.5em;color:#222}
table{border-collapse:collapse;font-size:13px}th,td{border:1px solid #ccc;padding:3px 6px;
vertical-align:top}th{background:#eee;cursor:pointer;user-select:none}
tr.degraded td{background:#fff3cd}tr.damaged td{background:#f8d7da}
td.why{max-width:28em;font-size:12px}td.samples{font-size:11px;white-space:nowrap}
img.plot{max-width:100%;display:block;margin:.4em 0 1.2em}
figure{display:inline-block;margin:0 6px 6px 0;font-size:12px;text-align:center}
p.warning{color:#a00}"""
# Click a header to sort by it (again: reverse); numbers sort as numbers, before words.
_SORT_JS = """document.querySelectorAll('th').forEach((th,i)=>th.onclick=()=>{
const tb=th.closest('table').tBodies[0],up=th.dataset.up!=='1';th.dataset.up=up?'1':'0';
const key=r=>{const c=r.cells[i];const v=c.dataset.v??c.textContent.trim();
const n=parseFloat(v);return isNaN(n)?[1,v.toLowerCase()]:[0,n]};
[...tb.rows].sort((a,b)=>{const x=key(a),y=key(b);
return (x[0]-y[0]||(x[1]>y[1]?1:x[1]<y[1]?-1:0))*(up?1:-1)}).forEach(r=>tb.appendChild(r))});"""


def _e(text: object) -> str:
    return html.escape(str(text))


def html_page(title: str, body: str, up: str = "") -> str:
    """A whole offline page: inline style and the table-sorting script, nothing fetched."""
    back = f'<p><a href="{up}index.html">all episodes</a></p>' if up else ""
    return (
        f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f'<meta name="generator" content="{GENERATOR}"><title>{_e(title)}</title>'
        f"<style>{_CSS}</style></head><body>{back}<h1>{_e(title)}</h1>\n{body}\n"
        f"<script>{_SORT_JS}</script></body></html>\n"
    )
