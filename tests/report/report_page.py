"""Parsing the report page for tests: tables, images, tags and text (html.parser)."""

from __future__ import annotations

import base64
import io
from html.parser import HTMLParser
from typing import Any

from PIL import Image


class Page(HTMLParser):
    """Collects the elements the tests look at."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.stack: list[tuple[str, dict[str, str]]] = []
        self.tags: list[tuple[str, dict[str, str]]] = []
        self.tables: list[dict[str, Any]] = []
        self.styles: list[str] = []
        self.html_attrs: dict[str, str] = {}
        self.text: list[str] = []
        self._cell: list[str] | None = None
        self._in_style = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = {k: v or "" for k, v in attrs}
        self.tags.append((tag, a))
        if tag == "html":
            self.html_attrs = a
        if tag == "style":
            self._in_style = True
        if tag == "table":
            self.tables.append({"attrs": a, "caption": "", "th": 0, "rows": [], "imgs": []})
        if self.tables and tag == "tr":
            self.tables[-1]["rows"].append([])
        if self.tables and tag in ("td", "th"):
            self._cell = []
            self.tables[-1]["rows"][-1].append({"tag": tag, "attrs": a, "text": "", "imgs": []})
            if tag == "th":
                self.tables[-1]["th"] += 1
        if tag == "caption":
            self._cell = []
        if tag == "img" and self.tables and self.tables[-1]["rows"] and self._cell is not None:
            self.tables[-1]["rows"][-1][-1]["imgs"].append(a)
        if tag not in ("img", "meta", "br", "wbr", "input", "link"):
            self.stack.append((tag, a))

    def handle_endtag(self, tag: str) -> None:
        if tag == "style":
            self._in_style = False
        if tag in ("td", "th") and self._cell is not None and self.tables:
            self.tables[-1]["rows"][-1][-1]["text"] = "".join(self._cell).strip()
            self._cell = None
        if tag == "caption" and self._cell is not None:
            self.tables[-1]["caption"] = "".join(self._cell).strip()
            self._cell = None
        while self.stack:
            if self.stack.pop()[0] == tag:
                break

    def handle_data(self, data: str) -> None:
        if self._in_style:
            self.styles.append(data)
        self.text.append(data)
        if self._cell is not None:
            self._cell.append(data)

    def imgs(self) -> list[dict[str, str]]:
        return [a for t, a in self.tags if t == "img"]

    def tables_of(self, cls: str) -> list[dict[str, Any]]:
        return [t for t in self.tables if cls in t["attrs"].get("class", "").split()]


def parse(text: str) -> Page:
    page = Page()
    page.feed(text)
    page.close()
    return page


def decode_png(src: str) -> Image.Image:
    prefix = "data:image/png;base64,"
    assert src.startswith(prefix), src[:40]
    data = base64.b64decode(src[len(prefix) :], validate=True)
    image = Image.open(io.BytesIO(data))
    image.verify()  # a valid PNG stream
    image = Image.open(io.BytesIO(data))
    image.load()
    assert image.format == "PNG"
    return image


def matrix_rows(table: dict[str, Any]) -> list[tuple[str, list[dict[str, Any]]]]:
    """``(row header text, value cells)`` of a matrix table, header row left out."""
    rows = []
    for row in table["rows"][1:]:
        header, *cells = row
        rows.append((header["text"], cells))
    return rows


def section_ids(page: Page) -> list[str]:
    """The ids of the page's sections, in order."""
    return [a["id"] for t, a in page.tags if t == "section"]


VOID = {"area", "br", "col", "embed", "hr", "img", "input", "link", "meta", "source", "wbr"}


class _Balance(HTMLParser):
    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.open: list[str] = []
        self.errors: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        if tag not in VOID:
            self.open.append(tag)

    def handle_startendtag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        pass  # <path ... /> in SVG: opens and closes

    def handle_endtag(self, tag: str) -> None:
        if not self.open or self.open[-1] != tag:
            self.errors.append(f"</{tag}> closes <{self.open[-1] if self.open else '-'}>")
            return
        self.open.pop()


def unbalanced(text: str) -> list[str]:
    """Tags closed out of order or never closed (void elements excepted); empty when well formed."""
    checker = _Balance()
    checker.feed(text)
    checker.close()
    return checker.errors + [f"<{tag}> never closed" for tag in checker.open]
