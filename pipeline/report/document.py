"""A small document model rendered twice: Markdown (images as files) and one self-contained HTML.

Sections are built once as a list of blocks, so the two outputs cannot disagree. Cells are
plain strings; a cell that has no number carries a footnote marker whose text says why
(``Notes``), so no table has an unexplained blank.
"""
from __future__ import annotations

import base64
import html
import re
from dataclasses import dataclass, field

_CODE = re.compile(r"`([^`]+)`")


class Notes:
    """Footnotes of one table: the same text gets the same marker ([a], [b], ...)."""

    def __init__(self):
        self._texts: dict[str, str] = {}
        self._common: dict[str, None] = {}  # what every value of the table shares: one line, no marker

    def common(self, text: str) -> None:
        self._common.setdefault(text, None)

    def mark(self, text: str) -> str:
        if text not in self._texts:
            k = len(self._texts)
            self._texts[text] = chr(ord("a") + k) if k < 26 else f"n{k}"
        return f"[{self._texts[text]}]"

    def cell(self, shown: str, why: str) -> str:
        return f"{shown} {self.mark(why)}"

    def lines(self) -> list[str]:
        head = [f"Every value: {'; '.join(self._common)}"] if self._common else []
        return head + [f"[{m}] {t}" for t, m in self._texts.items()]


@dataclass
class Table:
    columns: list[str]
    rows: list[list[str]]
    caption: str = ""
    source: str = ""                      # the artifact(s) the numbers came from
    groups: list[tuple[str, int]] | None = None  # spanning header over columns (HTML; Markdown prefixes)
    row_kinds: list[str] | None = None    # "published" rows are styled apart
    notes: list[str] = field(default_factory=list)

    def __post_init__(self):
        for r in self.rows:
            if len(r) != len(self.columns):
                raise ValueError(f"table {self.caption!r}: row of {len(r)} cells for {len(self.columns)} columns")
        if self.groups is not None and sum(n for _, n in self.groups) != len(self.columns):
            raise ValueError(f"table {self.caption!r}: header groups do not span the columns")


@dataclass
class Image:
    name: str        # file name under figures/
    png: bytes
    alt: str
    caption: str = ""


@dataclass
class Example:
    title: str
    image: Image | None
    missing_map: str | None             # why there is no map
    lines: list[tuple[str, str]]        # (who, instruction)
    caption: str = ""


class Document:
    def __init__(self, title: str):
        self.title = title
        self.blocks: list[tuple] = []

    def h(self, level: int, text: str):
        self.blocks.append(("h", level, text))

    def p(self, text: str):
        self.blocks.append(("p", text))

    def missing(self, what: str, reason: str):
        self.blocks.append(("missing", what, reason))

    def table(self, t: Table):
        self.blocks.append(("table", t))

    def image(self, img: Image):
        self.blocks.append(("img", img))

    def example(self, ex: Example):
        self.blocks.append(("example", ex))

    def images(self) -> list[Image]:
        out = []
        for b in self.blocks:
            if b[0] == "img":
                out.append(b[1])
            elif b[0] == "example" and b[1].image is not None:
                out.append(b[1].image)
        return out

    # ------------------------------------------------------------------ Markdown
    def markdown(self, figure_dir: str = "figures") -> str:
        out = [f"# {self.title}", ""]
        for b in self.blocks:
            kind = b[0]
            if kind == "h":
                out += ["#" * (b[1] + 1) + " " + b[2], ""]
            elif kind == "p":
                out += [b[1], ""]
            elif kind == "missing":
                out += [f"> **{b[1]}: missing.** {b[2]}", ""]
            elif kind == "table":
                out += _md_table(b[1]) + [""]
            elif kind == "img":
                im = b[1]
                out += [f"![{im.alt}]({figure_dir}/{im.name})", ""]
                if im.caption:
                    out += [f"*{im.caption}*", ""]
            elif kind == "example":
                ex = b[1]
                out += [f"**{ex.title}**", ""]
                if ex.image is not None:
                    out += [f"![{ex.image.alt}]({figure_dir}/{ex.image.name})", ""]
                else:
                    out += [f"> map missing: {ex.missing_map}", ""]
                out += [f"- *{_md_cell(who)}*: {_md_cell(text)}" for who, text in ex.lines] + [""]
                if ex.caption:
                    out += [f"*{ex.caption}*", ""]
        return "\n".join(out).rstrip() + "\n"

    # ---------------------------------------------------------------------- HTML
    def html(self) -> str:
        body = [f"<h1>{_inline(self.title)}</h1>"]
        heading = None  # a table captioned as the heading right above it shows the words once
        for b in self.blocks:
            kind = b[0]
            if kind == "h":
                body.append(f"<h{b[1] + 1}>{_inline(b[2])}</h{b[1] + 1}>")
            elif kind == "p":
                body.append(f"<p>{_inline(b[1])}</p>")
            elif kind == "missing":
                body.append(f'<p class="missing"><b>{_inline(b[1])}: missing.</b> {_inline(b[2])}</p>')
            elif kind == "table":
                body.append(_html_table(b[1], repeat_of=heading))
            elif kind == "img":
                body.append(_html_img(b[1]))
            elif kind == "example":
                ex = b[1]
                fig = _html_img(ex.image) if ex.image is not None else \
                    f'<p class="missing">map missing: {_inline(ex.missing_map)}</p>'
                items = "".join(f"<li><i>{_inline(w)}</i>: {_inline(t)}</li>" for w, t in ex.lines)
                cap = f'<p class="caption">{_inline(ex.caption)}</p>' if ex.caption else ""
                body.append(f'<div class="example"><h4>{_inline(ex.title)}</h4><div class="row">'
                            f'<div class="map">{fig}</div><ul class="instr">{items}</ul></div>{cap}</div>')
            heading = b[2] if kind == "h" else None
        return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
                f"<title>{html.escape(self.title)}</title><style>{_CSS}</style></head>\n<body>\n"
                + "\n".join(body) + "\n</body></html>\n")


def _md_cell(s) -> str:
    return str(s).replace("|", "\\|").replace("\n", " ")


def _md_table(t: Table) -> list[str]:
    cols = list(t.columns)
    if t.groups:  # Markdown has no spanning headers: prefix each column with its group
        k, named = 0, []
        for g, n in t.groups:
            named += [f"{g} {c}".strip() if g else c for c in cols[k:k + n]]
            k += n
        cols = named
    out = []
    if t.caption:
        out += [f"**{t.caption}**", ""]
    out.append("| " + " | ".join(_md_cell(c) for c in cols) + " |")
    out.append("|" + "|".join("---" for _ in cols) + "|")
    out += ["| " + " | ".join(_md_cell(c) for c in r) + " |" for r in t.rows]
    tail = []
    if t.source:
        tail.append(f"Source: {t.source}")
    tail += t.notes
    if tail:
        out += [""] + [f"{x}  " for x in tail]
    return out


def _inline(s) -> str:
    """HTML-escape, then render `code` spans."""
    return _CODE.sub(r"<code>\1</code>", html.escape(str(s)))


def _html_table(t: Table, repeat_of: str | None = None) -> str:
    # wide tables scroll inside their box instead of running off the page
    parts = ['<div class="wide"><table>']
    if t.caption and t.caption != repeat_of:
        parts.append(f"<caption>{_inline(t.caption)}</caption>")
    parts.append("<thead>")
    if t.groups:
        parts.append("<tr>" + "".join(f'<th colspan="{n}">{_inline(g)}</th>' for g, n in t.groups) + "</tr>")
    parts.append("<tr>" + "".join(f"<th>{_inline(c)}</th>" for c in t.columns) + "</tr></thead><tbody>")
    kinds = t.row_kinds or [""] * len(t.rows)
    for r, kind in zip(t.rows, kinds):
        cls = f' class="{kind}"' if kind else ""
        parts.append(f"<tr{cls}>" + "".join(f"<td>{_inline(c)}</td>" for c in r) + "</tr>")
    parts.append("</tbody></table></div>")
    tail = ([f"Source: {t.source}"] if t.source else []) + t.notes
    if tail:
        parts.append('<p class="notes">' + "<br>".join(_inline(x) for x in tail) + "</p>")
    return "".join(parts)


def _html_img(im: Image) -> str:
    data = base64.b64encode(im.png).decode("ascii")
    cap = f"<figcaption>{_inline(im.caption)}</figcaption>" if im.caption else ""
    return f'<figure><img alt="{html.escape(im.alt)}" src="data:image/png;base64,{data}">{cap}</figure>'


_CSS = """
body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:1em 0 0.3em;font-size:0.85em}
div.wide{overflow-x:auto;max-width:100%}
th,td{border:1px solid #bbb;padding:2px 6px;text-align:right}
th{background:#eee} td:first-child,td:nth-child(2){text-align:left}
caption{font-weight:bold;text-align:left;padding-bottom:4px}
tr.published td{color:#555;font-style:italic;background:#f7f7f7}
p.notes{font-size:0.8em;color:#444;margin-top:0}
p.missing{background:#fff4e5;border-left:4px solid #f0a030;padding:4px 8px}
figure{margin:0.5em 0} img{max-width:100%} figcaption,.caption{font-size:0.8em;color:#444}
.example .row{display:flex;gap:1em;align-items:flex-start}
.example .map{flex:0 0 55%} .example ul{flex:1;font-size:0.9em}
code{background:#f2f2f2;padding:0 2px}
"""
