"""Self-contained HTML and Markdown reports: sections of text, tables and embedded PNG figures."""

from __future__ import annotations

import base64
import html
import math
from dataclasses import dataclass, field
from pathlib import Path

STYLE = """
body { font-family: -apple-system, 'Segoe UI', Helvetica, Arial, sans-serif; max-width: 1200px; margin: 2em auto;
       padding: 0 1em; color: #222; line-height: 1.45; }
h1 { border-bottom: 2px solid #2e7d32; padding-bottom: .2em; }
h2 { margin-top: 2em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 1em 0; font-size: 0.92em; }
th, td { border: 1px solid #bbb; padding: 4px 10px; text-align: right; }
th { background: #eef3ee; }
td:first-child, th:first-child { text-align: left; }
figure { margin: 1em 0; }
figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.9em; color: #555; }
.note { color: #555; font-size: 0.92em; }
code { background: #f3f3f3; padding: 1px 4px; }
"""


def fmt(value, digits: int = 3) -> str:
    """A table cell: floats rounded, NaN as an en dash."""
    if isinstance(value, float):
        if math.isnan(value):
            return "–"
        return f"{value:.{digits}f}"
    return str(value)


@dataclass
class Table:
    """A table with a header row."""

    header: list[str]
    rows: list[list]
    caption: str = ""


@dataclass
class Figure:
    """A PNG file shown with a caption."""

    path: Path
    caption: str = ""


@dataclass
class Section:
    """A titled section: paragraphs, tables and figures, in order."""

    title: str
    items: list = field(default_factory=list)

    def text(self, paragraph: str) -> Section:
        """Append a paragraph (plain text, escaped)."""
        self.items.append(paragraph)
        return self

    def table(self, header: list[str], rows: list[list], caption: str = "") -> Section:
        """Append a table."""
        self.items.append(Table(header, rows, caption))
        return self

    def figure(self, path: Path, caption: str = "") -> Section:
        """Append a figure (embedded in the HTML, linked in the Markdown)."""
        self.items.append(Figure(Path(path), caption))
        return self


def _html_item(item) -> str:
    if isinstance(item, Table):
        head = "".join(f"<th>{html.escape(h)}</th>" for h in item.header)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(fmt(v))}</td>" for v in row) + "</tr>" for row in item.rows)
        cap = f"<caption>{html.escape(item.caption)}</caption>" if item.caption else ""
        return f"<table>{cap}<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
    if isinstance(item, Figure):
        if not item.path.is_file():
            return f"<p class='note'>(figure {html.escape(item.path.name)} was not produced)</p>"
        data = base64.b64encode(item.path.read_bytes()).decode()
        return (f"<figure><img alt='{html.escape(item.caption)}' src='data:image/png;base64,{data}'>"
                f"<figcaption>{html.escape(item.caption)}</figcaption></figure>")
    return f"<p>{html.escape(str(item))}</p>"


def render_html(title: str, sections: list[Section], intro: str = "") -> str:
    """The whole report as one HTML page with the figures embedded (no external files)."""
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
             f"<style>{STYLE}</style></head><body><h1>{html.escape(title)}</h1>"]
    if intro:
        parts.append(f"<p>{html.escape(intro)}</p>")
    for sec in sections:
        parts.append(f"<h2>{html.escape(sec.title)}</h2>")
        parts.extend(_html_item(item) for item in sec.items)
    parts.append("</body></html>")
    return "\n".join(parts)


def render_markdown(title: str, sections: list[Section], intro: str = "", base: Path | None = None) -> str:
    """The report as Markdown; figures are linked relative to `base`."""
    lines = [f"# {title}", ""]
    if intro:
        lines += [intro, ""]
    for sec in sections:
        lines += [f"## {sec.title}", ""]
        for item in sec.items:
            if isinstance(item, Table):
                if item.caption:
                    lines += [f"*{item.caption}*", ""]
                lines.append("| " + " | ".join(item.header) + " |")
                lines.append("|" + "---|" * len(item.header))
                lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in item.rows]
                lines.append("")
            elif isinstance(item, Figure):
                rel = item.path.relative_to(base) if base and item.path.is_relative_to(base) else item.path
                lines += [f"![{item.caption}]({rel})", "", f"*{item.caption}*", ""]
            else:
                lines += [str(item), ""]
    return "\n".join(lines)
