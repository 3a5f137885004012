"""Table 1 of the paper: labelled / total frames per sequence of EndoVis and RMIT, train and test.

  python -m experiments.table1 [--endovis_labels=DIR] [--endovis_root=DIR] [--rmit_root=DIR]
      [--synthetic_profile=quick] [--output_dir=results/table1]

Counts come from the annotation files found (ssl_pose/data/endovis.py, rmit.py); every cell shows
the paper's number beside ours. Data sources, each chosen only by its flags:

- EndoVis: --endovis_labels (the release's folder with train_labels/ and test_labels/), else the
  EndoVisPoseAnnotation/ folder of --endovis_root, else the synthetic stand-in.
- RMIT: --rmit_root, else the synthetic stand-in.

The synthetic stand-in (generated on first use, profile --synthetic_profile; see data/README.md)
only has the paper's sizes at profile "paper"; the header of the table names the source of each
dataset and says "SYNTHETIC" where the stand-in was used. Environment variables such as
SSL_POSE_ENDOVIS_LABELS are not read: pass the folder as a flag.

Writes table1.md, table1.csv, table1.tex and table1.json to --output_dir and prints the Markdown.
"""
from __future__ import annotations

import csv
import dataclasses
import os
import sys

from absl import flags

from ssl_pose import cli, config
from ssl_pose.data import endovis, layout, rmit
from ssl_pose.data.summary import sequence_counts
from ssl_pose.jsonfile import write_json

FLAGS = flags.FLAGS


def define_flags():
    """Defines the flags (only when run as a program, so that importing this module for its
    functions never clashes with the flags of other entry points)."""
    flags.DEFINE_string(
        "endovis_labels", None, "EndoVis label folder (train_labels/, test_labels/).")
    flags.DEFINE_string("endovis_root", None, "EndoVis root in the layout of data/README.md.")
    flags.DEFINE_string("rmit_root", None, "RMIT root in the layout of data/README.md.")
    flags.DEFINE_string(
        "synthetic_profile", "quick", "Profile of the synthetic stand-in used by default.")
    flags.DEFINE_string("output_dir", "results/table1", "Where table1.{md,csv,json} are written.")


SPLITS = ("train", "test")
# The paper's Table 1: (dataset, split) -> {sequence: (labelled, total)}.
PAPER_TABLE1 = {
    (config.ENDOVIS, "train"): {1: (210, 1107), 2: (240, 1125), 3: (252, 1124), 4: (238, 1123)},
    (config.ENDOVIS, "test"): {1: (80, 370), 2: (76, 375), 3: (76, 375), 4: (76, 375),
                               5: (301, 1500), 6: (301, 1500)},
    (config.RMIT, "train"): {1: (201, 201), 2: (111, 111), 3: (265, 271)},
    (config.RMIT, "test"): {1: (201, 201), 2: (111, 111), 3: (266, 276)},
}
COLUMNS = tuple((d, s) for d in config.DATASETS for s in SPLITS)
COLUMN_TITLES = {config.ENDOVIS: "EndoVis", config.RMIT: "RMIT"}
TOTAL = "Total"


@dataclasses.dataclass(frozen=True)
class Table1Row:
    """One cell of Table 1: ours (None where no data) beside the paper's (None where it has none).

    sequence is the sequence number, or "Total" for the sum over the column.
    """

    dataset: str
    split: str
    sequence: int | str
    labelled: int | None
    total: int | None
    paper_labelled: int | None
    paper_total: int | None

    @property
    def matches_paper(self) -> bool:
        return (self.labelled, self.total) == (self.paper_labelled, self.paper_total)


def build_table1(endovis_records_by_split, rmit_records_by_split) -> list[Table1Row]:
    """Rows of Table 1, column by column (EndoVis train, test, RMIT train, test).

    Args:
      endovis_records_by_split / rmit_records_by_split: ``{"train": records, "test": records}``
        (FrameRecords), or None when that dataset was not loaded.

    Returns:
      For each column, one row per sequence (the paper's and any others found, ascending) and a
      "Total" row; a column without data has labelled = total = None.
    """
    by_dataset = {config.ENDOVIS: endovis_records_by_split, config.RMIT: rmit_records_by_split}
    rows = []
    for dataset, split in COLUMNS:
        paper = PAPER_TABLE1[(dataset, split)]
        records = by_dataset[dataset]
        ours = sequence_counts(records[split]) if records is not None else {}
        for sequence in sorted(set(paper) | set(ours)):
            mine, theirs = ours.get(sequence, (None, None)), paper.get(sequence, (None, None))
            rows.append(Table1Row(dataset, split, sequence, *mine, *theirs))
        total = (sum(c[0] for c in ours.values()), sum(c[1] for c in ours.values()))
        rows.append(Table1Row(
            dataset, split, TOTAL, *(total if records is not None else (None, None)),
            sum(c[0] for c in paper.values()), sum(c[1] for c in paper.values())))
    return rows


def _pair(labelled, total) -> str:
    return "---" if labelled is None else f"{labelled} / {total}"


def _grid(rows: list[Table1Row]) -> tuple[list[str], list[list[tuple[str, bool]]]]:
    """(column titles, one list of (cell text, differs from the paper) per table row): the
    paper's layout, each cell ``ours (paper: theirs)``, the row title first."""
    header = [""] + [f"{COLUMN_TITLES[d]} {'training' if s == 'train' else 'testing'}"
                     for d, s in COLUMNS]
    cells = {(r.dataset, r.split, r.sequence): r for r in rows}
    sequences = sorted({r.sequence for r in rows if r.sequence != TOTAL}) + [TOTAL]
    body = []
    for sequence in sequences:
        out = [(f"Seq {sequence}" if sequence != TOTAL else TOTAL, True)]
        for dataset, split in COLUMNS:
            r = cells.get((dataset, split, sequence))
            if r is None or (r.labelled is None and r.paper_labelled is None):
                out.append(("---", False))
                continue
            cell = f"{_pair(r.labelled, r.total)} (paper: {_pair(r.paper_labelled, r.paper_total)})"
            out.append((cell, not r.matches_paper and r.labelled is not None))
        body.append(out)
    return header, body


def _source_lines(rows: list[Table1Row], sources: dict[str, str]) -> list[str]:
    """Where each dataset's data came from, and how many cells equal the paper's."""
    lines = [f"{COLUMN_TITLES[d]}: {sources[d]}" for d in config.DATASETS if d in sources]
    matched = sum(r.matches_paper for r in rows if r.labelled is not None)
    compared = sum(r.labelled is not None for r in rows)
    return lines + [f"{matched} of {compared} cells equal the paper's."]


def render_markdown(rows: list[Table1Row], sources: dict[str, str]) -> str:
    """The table in the paper's layout, each cell ``ours (paper: theirs)``, under a source header.

    Args:
      rows: from build_table1.
      sources: dataset name -> description of where its data came from.
    """
    lines = ["# Table 1: labelled / total frames per sequence", ""]
    lines += [f"- {line}" for line in _source_lines(rows, sources)] + [""]
    header, body = _grid(rows)
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for cells in body:
        lines.append("| " + " | ".join(f"**{text}**" if bold else text
                                       for text, bold in cells) + " |")
    lines += ["", "Bold: differs from the paper."]
    return "\n".join(lines) + "\n"


def render_latex(rows: list[Table1Row], sources: dict[str, str]) -> str:
    """The cells of ``render_markdown`` as a booktabs ``table``; cells that differ from the
    paper in bold, the sources in comments and the caption."""
    from ssl_pose.reproduction.render import latex_escape

    header, body = _grid(rows)
    notes = _source_lines(rows, sources)
    lines = ["% Table 1: labelled / total frames per sequence"] + [f"% {n}" for n in notes]
    lines += [r"\begin{table}[t]", r"\centering", r"\small",
              r"\begin{tabular}{l" + "c" * (len(header) - 1) + "}", r"\toprule",
              " & ".join(latex_escape(h) for h in header) + r" \\", r"\midrule"]
    for cells in body:
        lines.append(" & ".join(rf"\textbf{{{latex_escape(t)}}}" if bold and i else latex_escape(t)
                                for i, (t, bold) in enumerate(cells)) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    caption = ("Table 1: labelled / total frames per sequence (paper's in parentheses; bold: "
               "differs from the paper). " + "; ".join(notes))
    lines += [rf"\caption{{{latex_escape(caption)}}}", r"\end{table}"]
    return "\n".join(lines) + "\n"


def write_outputs(rows, sources, summaries, output_dir: str) -> str:
    """Writes table1.md, table1.csv, table1.tex, table1.json to ``output_dir``; returns the
    Markdown."""
    os.makedirs(output_dir, exist_ok=True)
    markdown = render_markdown(rows, sources)
    with open(os.path.join(output_dir, "table1.md"), "w", encoding="utf-8") as f:
        f.write(markdown)
    with open(os.path.join(output_dir, "table1.tex"), "w", encoding="utf-8") as f:
        f.write(render_latex(rows, sources))
    fields = [f.name for f in dataclasses.fields(Table1Row)] + ["matches_paper"]
    with open(os.path.join(output_dir, "table1.csv"), "w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        writer.writerow(fields)
        for r in rows:
            writer.writerow([getattr(r, name) for name in fields])
    doc = {
        "sources": sources,
        "rows": [dict(dataclasses.asdict(r), matches_paper=r.matches_paper) for r in rows],
        "quirks": {s.title: dict(s.counts) for s in summaries},
    }
    write_json(os.path.join(output_dir, "table1.json"), doc)
    return markdown


def _describe(dataset: str, root: str, plain: str) -> str:
    """``plain``, or a SYNTHETIC source line when ``root`` holds the stand-in's marker
    (``sources.describe_data``)."""
    from ssl_pose.data.sources import describe_data

    synthetic, described = describe_data(dataset, root)
    return f"{described}, not the real data" if synthetic else plain


def _synthetic(dataset: str, profile: str) -> tuple[str, str]:
    from ssl_pose.data.synthetic import ensure_synthetic

    root = ensure_synthetic(dataset, profile=profile)
    return root, _describe(dataset, root, root)


def load_endovis(labels_dir=None, root=None, synthetic_profile="quick"):
    """({split: records}, [summaries], source description) from the first source given."""
    if labels_dir is not None:
        parent = os.path.dirname(os.path.abspath(labels_dir))
        source = _describe(config.ENDOVIS, parent, f"labels from {labels_dir}")
    elif root is not None:
        labels_dir = layout.endovis_labels_dir(root)
        source = _describe(config.ENDOVIS, root, f"data at {root}")
    else:
        root, source = _synthetic(config.ENDOVIS, synthetic_profile)
        labels_dir = layout.endovis_labels_dir(root)
    loaded = {s: endovis.load_endovis_split(labels_dir, s, root=root) for s in SPLITS}
    return {s: r for s, (r, _) in loaded.items()}, [m for _, m in loaded.values()], source


def load_rmit(root=None, synthetic_profile="quick"):
    """({split: records}, [summaries], source description)."""
    if root is not None:
        source = _describe(config.RMIT, root, f"data at {root}")
    else:
        root, source = _synthetic(config.RMIT, synthetic_profile)
    loaded = {s: rmit.load_rmit_split(root, s) for s in SPLITS}
    return {s: r for s, (r, _) in loaded.items()}, [m for _, m in loaded.values()], source


def main(argv):
    del argv
    try:
        run()
    except (OSError, ValueError) as e:  # missing or malformed annotation files
        sys.exit(f"error: {e}")


def run():
    """Loads the data the flags name, builds, writes and prints the table."""
    endo, endo_summaries, endo_source = load_endovis(
        FLAGS.endovis_labels, FLAGS.endovis_root, FLAGS.synthetic_profile)
    rm, rm_summaries, rm_source = load_rmit(FLAGS.rmit_root, FLAGS.synthetic_profile)
    summaries = endo_summaries + rm_summaries
    for summary in summaries:
        summary.log()
    rows = build_table1(endo, rm)
    sources = {config.ENDOVIS: endo_source, config.RMIT: rm_source}
    print(write_outputs(rows, sources, summaries, FLAGS.output_dir), end="")
    print(f"\nWritten to {FLAGS.output_dir}/table1.{{md,csv,json}}")


if __name__ == "__main__":
    define_flags()
    cli.run(main)
