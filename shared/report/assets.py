"""The static files of the HTML pages (report and dashboard), read from ``web/``.

They are inlined into ``report.html`` (which must work opened from disk, offline) and
served by the dashboard, so one copy of the plotting code serves both
(docs/report.md §3). Kept as real ``.js``/``.css`` files so editors and linters see them.
"""

from __future__ import annotations

from functools import cache
from importlib.resources import files

__all__ = ["asset", "NAMES"]

NAMES = ("bpicert.css", "plot.js", "report.js", "dashboard.js")


@cache
def asset(name: str) -> str:
    """The text of one asset (cached: each is read once per process).

    Raises
    ------
    KeyError
        For a name not in :data:`NAMES`.
    """
    if name not in NAMES:
        raise KeyError(name)
    text = (files("bpicert.shared.report") / "web" / name).read_text(encoding="utf-8")
    # the assets are inlined into <script>/<style> elements: this would end them early
    if "</script" in text.lower() or "</style" in text.lower():
        raise ValueError(f"asset {name} contains a closing script/style tag")
    return text
