"""The report's HTML, written the one plain way every page is: escaped text (html.escape), tables,
figures and links, a page frame with a navigation bar, and one small style sheet.

No template engine and no JavaScript: a page is a string built here and written as UTF-8. Paths in
links are relative (POSIX) so that a site opens from file:// wherever it was copied.
"""

from __future__ import annotations

import html
import os
from collections.abc import Iterable, Sequence
from pathlib import Path

STYLE_NAME = "style.css"
#: The style sheet of every page: readable tables, thumbnails in a wrapping grid.
STYLE = """\
body { font-family: system-ui, sans-serif; margin: 0 1.5rem 2rem; color: #1d1d1f; }
nav { padding: 0.6rem 0; border-bottom: 1px solid #ccc; margin-bottom: 1rem; }
nav a { margin-right: 1.2rem; }
h1 { font-size: 1.5rem; } h2 { font-size: 1.2rem; margin-top: 2rem; }
table { border-collapse: collapse; margin: 0.5rem 0 1rem; font-size: 0.9rem; }
th, td { border: 1px solid #ccc; padding: 0.2rem 0.6rem; text-align: right; }
th { background: #f0f0f3; } td.text, th.text { text-align: left; }
caption { text-align: left; font-weight: 600; padding: 0.3rem 0; }
figure { display: inline-block; margin: 0.3rem; vertical-align: top; }
figcaption { font-size: 0.8rem; max-width: 340px; }
img { max-width: 100%; height: auto; border: 1px solid #ddd; }
.grid { display: flex; flex-wrap: wrap; }
.note { color: #555; font-size: 0.9rem; }
pre { background: #f6f6f8; padding: 0.5rem; overflow-x: auto; font-size: 0.8rem; }
"""


def esc(value: object) -> str:
    """Any value as escaped HTML text (quotes too, so it is safe in attributes)."""
    return html.escape(str(value), quote=True)


def number(value: float | int | None, pattern: str = "{:.2f}") -> str:
    """A table number: the pattern's rendering, or "-" for a missing or NaN value."""
    if value is None or (isinstance(value, float) and value != value):
        return "-"
    return pattern.format(value)


def link(href: str, text: object) -> str:
    return f'<a href="{esc(href)}">{esc(text)}</a>'


def image(src: str, alt: str, width: int | None = None, height: int | None = None) -> str:
    """An img with its size in px when known (the page lays out before the picture loads)."""
    size = f' width="{width}" height="{height}"' if width and height else ""
    return f'<img src="{esc(src)}" alt="{esc(alt)}"{size}>'


def figure(content: str, caption: str) -> str:
    """A picture (already HTML) with its caption (already HTML)."""
    return f"<figure>{content}<figcaption>{caption}</figcaption></figure>"


def table(
    headers: Sequence[str],
    rows: Iterable[Sequence[object]],
    caption: str | None = None,
    text_columns: int = 1,
) -> str:
    """A table of escaped cells (no header row when headers is empty); the first text_columns
    columns are left-aligned text."""

    def cell(tag: str, n: int, value: object) -> str:
        kind = ' class="text"' if n < text_columns else ""
        return f"<{tag}{kind}>{esc(value)}</{tag}>"

    head = "".join(cell("th", n, h) for n, h in enumerate(headers))
    head = f"<thead><tr>{head}</tr></thead>" if head else ""
    body = "".join(
        "<tr>" + "".join(cell("td", n, v) for n, v in enumerate(row)) + "</tr>" for row in rows
    )
    title = f"<caption>{esc(caption)}</caption>" if caption else ""
    return f"<table>{title}{head}<tbody>{body}</tbody></table>"


def paragraph(text: str, note: bool = False) -> str:
    """Escaped text as a paragraph (a quieter one when note)."""
    return f"<p{' class=note' if note else ''}>{esc(text)}</p>"


def relative(target: Path, page: Path) -> str:
    """The link from a page file to target, relative and in POSIX form."""
    return Path(os.path.relpath(target, page.parent)).as_posix()


def write_page(
    path: Path, title: str, body: str, root: Path, nav: Sequence[tuple[Path, str]] = ()
) -> Path:
    """Write one complete page: head (title, the site's style sheet under root), navigation
    links (target file, text) and body HTML; the style sheet is written beside root's index."""
    path.parent.mkdir(parents=True, exist_ok=True)
    style = root / STYLE_NAME
    if not style.is_file():
        style.write_text(STYLE)
    links = " ".join(link(relative(target, path), text) for target, text in nav)
    document = (
        "<!DOCTYPE html>\n<html lang=en><head><meta charset=utf-8>"
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{esc(title)}</title>"
        # An empty icon: otherwise a browser asks for /favicon.ico, which a static site lacks.
        '<link rel="icon" href="data:,">'
        f'<link rel="stylesheet" href="{esc(relative(style, path))}">'
        f"</head><body><nav>{links}</nav><h1>{esc(title)}</h1>\n{body}\n</body></html>\n"
    )
    path.write_text(document, encoding="utf-8")
    return path
