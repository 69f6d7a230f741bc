"""The pieces of the HTML reports: the style sheet, value formatting, tables, figures."""

from __future__ import annotations

import html
import math
from pathlib import Path

__all__ = ["ReportError", "CSS", "fmt", "table", "img", "head"]


class ReportError(ValueError):
    """A folder that is not a results folder (the message says what is missing)."""

CSS = """body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1.5em}td,th{border:1px solid #ccc;padding:3px 8px;font-size:13px}
th{background:#f3f3f3;text-align:left}td.n{text-align:right;font-family:monospace}img{max-width:100%;margin:0.5em 0}
h2{border-bottom:1px solid #ddd;padding-bottom:3px}code{background:#f5f5f5;padding:1px 4px}"""


def fmt(v) -> str:
    """A value as a table cell shows it (4 significant digits, "-" for None), HTML-escaped."""
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else str(v)
    if isinstance(v, (list, tuple)):
        return ", ".join(fmt(x) for x in v)
    if isinstance(v, dict):
        return "; ".join(f"{k} {fmt(x)}" for k, x in v.items())
    return html.escape(str(v))


def table(rows: list[list], head: list[str]) -> str:
    """An HTML table: numbers right-aligned."""
    h = "".join(f"<th>{html.escape(c)}</th>" for c in head)
    body = "".join("<tr>" + "".join(f"<td class='n'>{fmt(c)}</td>" if isinstance(c, (int, float)) or c is None
                                    else f"<td>{fmt(c)}</td>" for c in r) + "</tr>" for r in rows)  # fmt: skip
    return f"<table><tr>{h}</tr>{body}</table>"


def img(fig: Path, name: str, caption: str) -> str:
    """A figure of ``fig`` with its caption, or nothing if the file is not there."""
    if not (fig / name).is_file():
        return ""
    return f"<figure><img src='figures/{html.escape(name)}' alt='{html.escape(caption)}'><figcaption>{html.escape(caption)}</figcaption></figure>"


def head(title: str) -> str:
    """The document's start: the title and the style sheet."""
    return f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title><style>{CSS}</style></head><body>"
