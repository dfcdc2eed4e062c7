"""A report's two renderings: Markdown (figures linked relative to ``report/``) and one self-contained HTML page.

The HTML page embeds its figures as base64 PNG and inlines :data:`STYLE`, so it needs no external
resource; both renderings list the missing results right after the header.
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

from reports.blocks import Block, Heading, Missing, Paragraph, Report, TableBlock, VideoBlock


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def to_markdown(report: Report) -> str:
    out: list[str] = []
    for block in report.blocks[:2]:
        out += markdown_block(block, report)
    out.append("## Missing results\n")
    out.append(
        "\n".join(f"- {m.what}: run `{m.command}`" for m in report.missing) + "\n"
        if report.missing
        else "None: every section below has its results.\n"
    )
    for block in report.blocks[2:]:
        out += markdown_block(block, report)
    return "\n".join(out)


def markdown_block(block: Block, report: Report) -> list[str]:
    if isinstance(block, Heading):
        return [f"{'#' * block.level} {block.text}\n"]
    if isinstance(block, Paragraph):
        return [block.text + "\n"]
    if isinstance(block, Missing):
        return [f"**Missing:** {block.what}. Run `{block.command}`.\n"]
    if isinstance(block, TableBlock):
        lines = ["| " + " | ".join(_md_cell(h) for h in block.headers) + " |", "|" + "---|" * len(block.headers)]
        lines += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in block.rows]
        return ["\n".join(lines), f"\n*{block.caption}*\n", *([f"Reading: {block.reading}\n"] if block.reading else [])]
    link = Path("..") / block.path.relative_to(report.run.root)
    if isinstance(block, VideoBlock):
        poster = Path("..") / block.poster.relative_to(report.run.root)
        return [f"[![{block.path.stem}]({poster})]({link})\n", f"*{block.caption}*\n"]
    return [f"![{block.path.stem}]({link})\n", f"*{block.caption}*\n"]


STYLE = (
    "body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}\n"
    "table{border-collapse:collapse;margin:.5em 0;font-size:.9em}"
    "th,td{border:1px solid #ccc;padding:.25em .5em;text-align:right}\n"
    "th:first-child,td:first-child{text-align:left}th{background:#f3f3f3}"
    ".caption{font-size:.85em;color:#555;margin-bottom:1.5em}\n"
    ".missing{color:#a00}img,video{max-width:100%}"
)
"""The report page's style sheet (inlined: the page has no external resource)."""


def to_html(report: Report) -> str:
    title = f"{html.escape(report.run.name)} report"
    parts = [
        f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{title}</title><style>{STYLE}</style></head><body>"
    ]
    for i, block in enumerate(report.blocks):
        if i == 2:
            parts.append("<h2>Missing results</h2>")
            items = "".join(
                f"<li>{html.escape(m.what)}: run <code>{html.escape(m.command)}</code></li>" for m in report.missing
            )
            parts.append(
                f"<ul class='missing'>{items}</ul>"
                if report.missing
                else "<p>None: every section below has its results.</p>"
            )
        parts.append(_html_block(block, report))
    parts.append("</body></html>")
    return "\n".join(parts)


def _html_block(block: Block, report: Report) -> str:
    if isinstance(block, VideoBlock):
        src, poster = (html.escape(str(Path("..") / p.relative_to(report.run.root))) for p in block.files)
        source = f"<source src='{src}' type='{html.escape(block.mime)}'>"
        video = f"<video controls preload='none' poster='{poster}'>{source}<a href='{src}'>{src}</a></video>"
        return f"<figure>{video}<figcaption class='caption'>{html.escape(block.caption)}</figcaption></figure>"
    if isinstance(block, Heading):
        return f"<h{block.level}>{html.escape(block.text)}</h{block.level}>"
    if isinstance(block, Paragraph):
        return f"<p>{html.escape(block.text)}</p>"
    if isinstance(block, Missing):
        command = f"<code>{html.escape(block.command)}</code>"
        return f"<p class='missing'><b>Missing:</b> {html.escape(block.what)}. Run {command}.</p>"
    if isinstance(block, TableBlock):
        head = "".join(f"<th>{html.escape(h)}</th>" for h in block.headers)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in block.rows)
        reading = f"<p class='reading'>Reading: {html.escape(block.reading)}</p>" if block.reading else ""
        return f"<table><tr>{head}</tr>{body}</table><div class='caption'>{html.escape(block.caption)}</div>{reading}"
    data = base64.b64encode(block.path.read_bytes()).decode("ascii")
    image = f"<img alt='{html.escape(block.path.stem)}' src='data:image/png;base64,{data}'>"
    return f"<figure>{image}<figcaption class='caption'>{html.escape(block.caption)}</figcaption></figure>"
