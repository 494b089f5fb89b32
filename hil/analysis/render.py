"""Rendering of ``hil analyze``'s report blocks (:func:`hil.analysis.report.build`) as Markdown
and as one self-contained HTML page, and the figures' captions.

The blocks: ``("h", text)``, ``("h2", text)``, ``("p", text)``, ``("ul", items)``,
``("table", header, rows)``, ``("figure", file_name, blocks[, "wide"])`` (a figure with the
blocks that belong beside it, or below it when wide; without the figure file only the blocks),
``("verdict", css_class, blocks)`` (the verdict's box) and ``("figures", heading)`` (every
figure not placed yet, under that heading; nothing when every figure is placed).
"""

from __future__ import annotations

import base64
import html as _html
from pathlib import Path
from typing import Any

__all__ = ["CAPTIONS", "WIDE_TABLE", "caption", "to_html", "to_markdown"]

CAPTIONS = {
    "delay_trace.png": "Time delay in the communication channel, T = T_ms + T_sm (the paper's Figs. 12, 16)",
    "stability_conditions.png": "Stability conditions with their thresholds, the peak marked, up to the loop's "
    "Nyquist frequency (the paper's Figs. 13, 17, 21)",
    "position_tracking.png": "Position tracking: K_p x_m, the delayed reference and x_s (the paper's Figs. 14, 18, 22)",
    "force_tracking.png": "Force tracking: F_h and F_r (the paper's Figs. 15, 19, 23)",
    "delay_histogram.png": "One-way delays: recorded against an independent draw of the profile",
    "estimators.png": "Delay estimators against the true round trip",
    "envelope.png": "Verdict evidence: oscillation amplitude per window",
    "passivity.png": "Passivity observer of the communication channel",
    "frf.png": "Frequency response F_h -> F_r against the loop model, with coherence",
    "loop_jitter.png": "Loop jitter of the master and slave nodes",
    "scheme_signals.png": "The control scheme's own telemetry values",
    "nyquist.png": "Nyquist curve of the exact stability test",
}


def caption(name: str) -> str:
    """The caption of a figure file of the report (its file name when it has none)."""
    if name.startswith("condition_"):
        cond, _, scaling = name.removeprefix("condition_").removesuffix(".png").rpartition("_")
        label = f"({cond})" if cond.isdigit() else "small gain"
        return f"Stability condition {label}, {scaling} scaling, with its threshold (the paper's Figs. 13, 17, 21)"
    return CAPTIONS.get(name, name)


# --- rendering -----------------------------------------------------------------------------------


def _md_cell(c: Any) -> str:
    """A Markdown table cell: ``|`` escaped, so headers such as ``p99 |error|`` stay one cell."""
    return str(c).replace("|", "\\|")


def to_markdown(blocks: list[tuple], figures: list[Path]) -> str:
    """The report as GitHub-flavoured Markdown (figures as relative image links)."""
    by_name = {p.name: p for p in figures}
    placed: set[str] = set()
    lines: list[str] = []

    def image(p: Path) -> None:
        placed.add(p.name)
        lines.extend([f"![{caption(p.name)}]({p.name})", "", f"*{caption(p.name)}* (`{p.name}`)", ""])

    def render(blk: tuple) -> None:
        kind = blk[0]
        if kind == "h":
            lines.extend([f"# {blk[1]}", ""])
        elif kind == "h2":
            lines.extend([f"## {blk[1]}", ""])
        elif kind == "p":
            lines.extend([blk[1], ""])
        elif kind == "ul":
            lines.extend([f"- {item}" for item in blk[1]] + [""])
        elif kind == "table":
            head, rows = blk[1], blk[2]
            lines.append("| " + " | ".join(_md_cell(h) for h in head) + " |")
            lines.append("|" + "---|" * len(head))
            lines.extend("| " + " | ".join(_md_cell(c) for c in r) + " |" for r in rows)
            lines.append("")
        elif kind == "verdict":
            for inner in blk[2]:
                render(inner)
        elif kind == "figure":
            for inner in blk[2]:
                render(inner)
            if blk[1] in by_name:
                image(by_name[blk[1]])
        elif kind == "figures":
            rest = [p for p in figures if p.name not in placed]
            if rest:
                lines.extend([f"## {blk[1]}", ""])
            for p in rest:
                image(p)

    for blk in blocks:
        render(blk)
    return "\n".join(lines)


def _inline(text: str) -> str:
    """HTML of a paragraph: escaped, with ``**bold**`` and ```code``` spans."""
    out, bold, code = [], False, False
    i = 0
    while i < len(text):
        if text.startswith("**", i) and not code:
            out.append("</b>" if bold else "<b>")
            bold = not bold
            i += 2
        elif text[i] == "`":
            out.append("</code>" if code else "<code>")
            code = not code
            i += 1
        else:
            out.append(_html.escape(text[i]))
            i += 1
    return "".join(out) + ("</code>" if code else "") + ("</b>" if bold else "")


STYLE = (
    "body{font-family:system-ui,sans-serif;max-width:1200px;margin:1.5em auto;padding:0 1em;color:#222;"
    "line-height:1.4}"
    "h1{font-size:1.5em}h2{font-size:1.2em;margin-top:1.6em;border-bottom:1px solid #ddd;padding-bottom:0.2em}"
    "table{border-collapse:collapse;margin:0.5em 0 1em}td,th{border:1px solid #ccc;padding:3px 8px;"
    "text-align:left;font-size:0.85em;vertical-align:top}th{background:#f0f0f0}"
    "td:nth-child(n+2){font-variant-numeric:tabular-nums}"
    "img{max-width:100%;height:auto}figure{margin:0}figcaption{font-size:0.85em;color:#555;margin-top:0.2em}"
    "code{background:#f4f4f4;padding:0 0.2em;word-break:break-all}"
    ".pair{display:flex;flex-wrap:wrap;gap:1.2em;align-items:flex-start;margin:0.8em 0 1.2em}"
    ".pair>figure{flex:1 1 560px;max-width:760px}.pair>.side{flex:1 1 320px;min-width:0;overflow-x:auto}"
    ".pair.wide>figure{flex-basis:100%;max-width:100%}.pair.wide>.side,.pair.below>.side{flex-basis:100%}"
    "td:not(:first-child):not(:last-child){white-space:nowrap}"
    ".verdict{border:2px solid #888;border-left-width:10px;border-radius:4px;padding:0.4em 1em;margin:1em 0;"
    "background:#fafafa}.verdict>p:first-child{font-size:1.15em}"
    ".verdict.ok{border-color:#2e7d32;background:#f1f8f1}.verdict.bad{border-color:#c62828;background:#fdf1f1}"
    ".verdict.warn{border-color:#ef8f00;background:#fff8ec}"
)


#: Tables with more columns than this go below their figure rather than beside it.
WIDE_TABLE = 5


def to_html(blocks: list[tuple], figures: list[Path], *, title: str) -> str:
    """The report as one self-contained HTML page (images as ``data:`` URIs)."""
    by_name = {p.name: p for p in figures}
    placed: set[str] = set()

    def figure(p: Path) -> str:
        placed.add(p.name)
        data = base64.b64encode(p.read_bytes()).decode("ascii")
        return (
            f'<figure><img alt="{_html.escape(caption(p.name))}" src="data:image/png;base64,{data}">'
            f"<figcaption>{_html.escape(caption(p.name))} ({_html.escape(p.name)})</figcaption></figure>"
        )

    def render(blk: tuple) -> str:
        kind = blk[0]
        if kind == "h":
            return f"<h1>{_inline(blk[1])}</h1>"
        if kind == "h2":
            return f"<h2>{_inline(blk[1])}</h2>"
        if kind == "p":
            return f"<p>{_inline(blk[1])}</p>"
        if kind == "ul":
            return "<ul>" + "".join(f"<li>{_inline(x)}</li>" for x in blk[1]) + "</ul>"
        if kind == "table":
            head = "".join(f"<th>{_html.escape(str(h))}</th>" for h in blk[1])
            body = "".join("<tr>" + "".join(f"<td>{_html.escape(str(c))}</td>" for c in r) + "</tr>" for r in blk[2])
            return f"<table><tr>{head}</tr>{body}</table>"
        if kind == "verdict":
            return f'<div class="verdict {_html.escape(blk[1])}">' + "".join(render(b) for b in blk[2]) + "</div>"
        if kind == "figure":
            side = "".join(render(b) for b in blk[2])
            if blk[1] not in by_name:
                return side
            # a wide figure spans the page above its table; a table too wide to sit beside its
            # figure goes below it
            if blk[3:] == ("wide",):
                css = "pair wide"
            elif any(b[0] == "table" and len(b[1]) > WIDE_TABLE for b in blk[2]):
                css = "pair below"
            else:
                css = "pair"
            return f'<div class="{css}">{figure(by_name[blk[1]])}<div class="side">{side}</div></div>'
        if kind == "figures":
            rest = [p for p in figures if p.name not in placed]
            if not rest:
                return ""
            return f"<h2>{_inline(blk[1])}</h2>" + "".join(f'<div class="pair">{figure(p)}</div>' for p in rest)
        raise ValueError(f"report block: unknown kind {kind!r}")

    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{_html.escape(title)}</title>",
        f"<style>{STYLE}</style></head><body>",
    ]
    parts += [render(blk) for blk in blocks]
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"
