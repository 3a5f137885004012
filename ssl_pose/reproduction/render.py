"""A computed paper table, and its Markdown, CSV, LaTeX (booktabs) and JSON writers.

A :class:`TableResult` holds one or more :class:`Panel` (e.g. one per metric rule), each a grid
of rows x columns whose cells carry our numbers beside the paper's. Numbers are in the paper's
units: precision, recall and F1 in percent, RMSE and MAE in original-frame pixels, map MSE
raw. A column can hold several metrics (``96 / 96 / 4.44``, as the paper prints them) and can be
``published_only`` (Du et al.'s numbers, which we do not compute).

Every writer puts our number first and the paper's next to it, under a header that names the
profile and the data (SYNTHETIC or real).
"""
from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
from typing import Any

DECIMALS = {"precision": 1, "recall": 1, "f1": 1, "rmse": 2, "mae": 2, "mae_tp": 2, "map_mse": 6,
            "labelled": 0, "total": 0}
MISSING = "-"


@dataclasses.dataclass(frozen=True)
class Column:
    """A column: its title, the metrics of each cell, and whether only published numbers
    (no ours) fill it."""

    title: str
    metrics: tuple[str, ...]
    published_only: bool = False


@dataclasses.dataclass
class Panel:
    """One grid of a table.

    Attributes:
      title: e.g. "metric rule: paper" ("" for a table with one panel).
      row_header: title of the row-label column (e.g. "Keypoint").
      rows: row labels, in order.
      columns: the Columns, in order.
      ours / paper: ``(row index, column index) -> values`` (one per metric of the column;
        None where there is no number). Missing keys render as "-".
    """

    title: str
    row_header: str
    rows: tuple[str, ...]
    columns: tuple[Column, ...]
    ours: dict[tuple[int, int], tuple[float | None, ...]]
    paper: dict[tuple[int, int], tuple[float | None, ...]]


@dataclasses.dataclass
class TableResult:
    """A computed table: number, title, header lines (profile, data, checkpoints), panels,
    notes, and the runs behind it (for JSON: settings, commit, metrics, wall time)."""

    number: int
    title: str
    header: list[str]
    panels: list[Panel]
    notes: list[str] = dataclasses.field(default_factory=list)
    runs: list[dict] = dataclasses.field(default_factory=list)


def _is_missing(v) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v))


def format_ours(value, metric: str) -> str:
    """Our number with the paper's precision for ``metric`` (1 decimal for percentages, 2 for
    pixels, 6 for map MSE); "-" for None / NaN."""
    if _is_missing(value):
        return MISSING
    decimals = DECIMALS.get(metric, 3)
    return f"{value:.{decimals}f}"


def format_paper(value) -> str:
    """A published number as printed (no trailing zeros); "-" for None."""
    return MISSING if _is_missing(value) else f"{value:g}"


def _cell(values, metrics, formatter) -> str:
    if values is None:
        return MISSING
    if formatter is format_paper:
        return " / ".join(format_paper(v) for v in values)
    return " / ".join(format_ours(v, m) for v, m in zip(values, metrics))


def _column_titles(column: Column) -> list[str]:
    if column.published_only:
        return [f"{column.title} (published)"]
    return [column.title, "paper"]


def _panel_grid(panel: Panel) -> tuple[list[str], list[list[str]]]:
    """(header cells, body rows of cells) of a panel: ours then paper per column."""
    header = [panel.row_header]
    for column in panel.columns:
        header += _column_titles(column)
    body = []
    for i, row in enumerate(panel.rows):
        cells = [row]
        for j, column in enumerate(panel.columns):
            if not column.published_only:
                cells.append(_cell(panel.ours.get((i, j)), column.metrics, format_ours))
            cells.append(_cell(panel.paper.get((i, j)), column.metrics, format_paper))
        body.append(cells)
    return header, body


def _metric_hint(panel: Panel) -> str:
    names = []
    for column in panel.columns:
        joined = " / ".join(column.metrics)
        if joined not in names:
            names.append(joined)
    return "; ".join(names)


def to_markdown(table: TableResult) -> str:
    """The table as Markdown: a title, the header as a list, one grid per panel, the notes."""
    lines = [f"# Table {table.number}: {table.title}", ""]
    lines += [f"- {h}" for h in table.header] + [""]
    for panel in table.panels:
        if panel.title:
            lines += [f"## {panel.title}", ""]
        if any(len(c.metrics) > 1 for c in panel.columns):
            lines += [f"Cells: {_metric_hint(panel)}.", ""]
        header, body = _panel_grid(panel)
        lines.append("| " + " | ".join(header) + " |")
        lines.append("|" + "---|" * len(header))
        lines += ["| " + " | ".join(cells) + " |" for cells in body]
        lines.append("")
    if table.notes:
        lines += ["Notes:", ""] + [f"- {n}" for n in table.notes] + [""]
    return "\n".join(lines)


CSV_FIELDS = ("table", "panel", "row", "column", "metric", "ours", "paper")


def to_csv(table: TableResult) -> str:
    """Long format, one line per (panel, row, column, metric): ours and the paper's value
    (empty where absent)."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(CSV_FIELDS)
    for panel in table.panels:
        for i, row in enumerate(panel.rows):
            for j, column in enumerate(panel.columns):
                ours = panel.ours.get((i, j))
                paper = panel.paper.get((i, j))
                for k, metric in enumerate(column.metrics):
                    mine = "" if column.published_only or ours is None or _is_missing(ours[k]) \
                        else repr(float(ours[k]))
                    theirs = "" if paper is None or _is_missing(paper[k]) else f"{paper[k]:g}"
                    writer.writerow([table.number, panel.title, row, column.title, metric,
                                     mine, theirs])
    return out.getvalue()


_LATEX_SPECIAL = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#",
                  "_": r"\_", "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}",
                  "^": r"\textasciicircum{}", "ε": r"$\epsilon$", "ξ": r"$\xi$"}


def latex_escape(text: str) -> str:
    """``text`` with LaTeX's special characters escaped (ε, ξ as math symbols)."""
    return "".join(_LATEX_SPECIAL.get(ch, ch) for ch in str(text))


def to_latex(table: TableResult) -> str:
    """A booktabs ``table`` environment, one ``tabular`` per panel; each column spans an
    "ours" and a "paper" sub-column (published-only columns one)."""
    lines = [f"% Table {table.number}: {table.title}"]
    lines += [f"% {h}" for h in table.header]
    lines += [r"\begin{table}[t]", r"\centering", r"\small"]
    for panel in table.panels:
        widths = [1 if c.published_only else 2 for c in panel.columns]
        lines.append(r"\begin{tabular}{l" + "".join("c" * w for w in widths) + "}")
        lines.append(r"\toprule")
        if panel.title:
            lines.append(rf"\multicolumn{{{1 + sum(widths)}}}{{l}}{{\emph{{"
                         rf"{latex_escape(panel.title)}}}}} \\")
            lines.append(r"\midrule")
        top, rules, col = [""], [], 2
        for column, w in zip(panel.columns, widths):
            title = latex_escape(_column_titles(column)[0])
            top.append(rf"\multicolumn{{{w}}}{{c}}{{{title}}}" if w > 1 else title)
            if w > 1:
                rules.append(rf"\cmidrule(lr){{{col}-{col + w - 1}}}")
            col += w
        lines.append(" & ".join(top) + r" \\")
        if rules:
            lines.append(" ".join(rules))
        sub = [latex_escape(panel.row_header)]
        for column in panel.columns:
            sub += ["published"] if column.published_only else ["ours", "paper"]
        lines.append(" & ".join(sub) + r" \\")
        lines.append(r"\midrule")
        _, body = _panel_grid(panel)
        for cells in body:
            lines.append(" & ".join(latex_escape(c) for c in cells) + r" \\")
        lines.append(r"\bottomrule")
        lines.append(r"\end{tabular}")
    caption = f"Table {table.number}: {table.title}. " + " ".join(table.header)
    lines.append(rf"\caption{{{latex_escape(caption)}}}")
    lines.append(r"\end{table}")
    return "\n".join(lines) + "\n"


def _json_value(v):
    return None if _is_missing(v) else float(v)


def to_json(table: TableResult) -> dict[str, Any]:
    """Everything of the table as a JSON-serialisable dict (NaN as null)."""
    panels = []
    for panel in table.panels:
        cells = []
        for i, row in enumerate(panel.rows):
            for j, column in enumerate(panel.columns):
                ours, paper = panel.ours.get((i, j)), panel.paper.get((i, j))
                cells.append({
                    "row": row, "column": column.title,
                    "ours": None if column.published_only or ours is None else
                    {m: _json_value(v) for m, v in zip(column.metrics, ours)},
                    "paper": None if paper is None else
                    {m: _json_value(v) for m, v in zip(column.metrics, paper)},
                })
        panels.append({"title": panel.title, "row_header": panel.row_header,
                       "rows": list(panel.rows),
                       "columns": [dataclasses.asdict(c) for c in panel.columns],
                       "cells": cells})
    return {"table": table.number, "title": table.title, "header": table.header,
            "notes": table.notes, "panels": panels, "runs": table.runs}


def write_table(table: TableResult, directory: str) -> dict[str, str]:
    """Writes tableN.md, .csv, .tex and .json into ``directory``; returns {suffix: path}."""
    os.makedirs(directory, exist_ok=True)
    stem = os.path.join(directory, f"table{table.number}")
    texts = {"md": to_markdown(table), "csv": to_csv(table), "tex": to_latex(table),
             "json": json.dumps(to_json(table), indent=1, default=str) + "\n"}
    paths = {}
    for suffix, text in texts.items():
        paths[suffix] = f"{stem}.{suffix}"
        with open(paths[suffix], "w", encoding="utf-8", newline="") as f:
            f.write(text)
    return paths
