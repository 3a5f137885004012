"""Regenerate the paper's tables: train and evaluate what each needs, then print and write it.

    python -m experiments.tables --table=N [--profile=quick|smoke|paper] [--data_root=DIR]
        [--endovis_root=DIR] [--rmit_root=DIR] [--endovis_labels=DIR]
        [--results_dir=results] [--force] [--nosweep_scale]
    python -m experiments.tables --table=all ...

N is 1..12 (numbered as in the paper's source); ``all`` makes every table in order, carrying
on past a table that fails and reporting the failures at the end. Each table prints in the
paper's shape, our number beside the paper's published one (and Du et al.'s where the paper
shows them), under a header naming the profile and the data (SYNTHETIC or real), and is
written to <results_dir>/tableN/tableN.{md,csv,tex,json}; the JSON holds every run's settings,
commands, git commit, metrics and wall time.

Profiles (ssl_pose/reproduction/profiles.py): ``quick`` (default) trains reduced models on the
synthetic stand-in; ``smoke`` tiny ones (tests); ``paper`` the paper's settings on the real
data, which it requires: --data_root=DIR holding DIR/endovis/ and DIR/rmit/ in the layouts of
data/README.md, or --endovis_root / --rmit_root (and --endovis_labels when the EndoVis labels
live elsewhere). The quick profile trains the many models of Tables 4, 7 and 8 at a smaller
sweep scale (profiles.py); --nosweep_scale trains them at the main scale.

Runs go through the commands a user would type (python -m experiments.train / evaluate /
pseudo_label), their output streamed through. Trained models are cached in
<results_dir>/runs/<dataset>-<method>-<variant>-<settings hash>/ and shared by every table that
needs them; a changed setting gives a new folder. --force trains and evaluates every run of
the requested tables again. EndoVis tables computed with the paper's metric rule are also
evaluated with the original code's rule and show both (README.md, "Metric rules").

Table 1 (frame counts) is made by experiments.table1's functions from the same data flags.
"""
from __future__ import annotations

import os
import sys

from absl import app, flags

from ssl_pose import cli

FLAGS = flags.FLAGS


def define_flags() -> None:
    """Defines the command's flags; run() calls it, so importing the module defines none."""
    if "results_dir" in FLAGS:  # already defined in this process
        return
    flags.DEFINE_string("table", None, "Table number 1..12, or 'all'.")
    flags.DEFINE_string("profile", "quick", "Run sizes: quick, smoke or paper.")
    flags.DEFINE_string("data_root", None, "Folder holding endovis/ and rmit/ (data/README.md); "
                        "default: the synthetic stand-in (profiles quick and smoke).")
    flags.DEFINE_string("endovis_root", None, "EndoVis root; overrides <data_root>/endovis.")
    flags.DEFINE_string("rmit_root", None, "RMIT root; overrides <data_root>/rmit.")
    flags.DEFINE_string("endovis_labels", None, "EndoVis label folder, if not under the root.")
    flags.DEFINE_string("results_dir", "results", "Where runs/ and tableN/ are written.")
    flags.DEFINE_bool("force", False, "Train and evaluate the requested tables' runs again.")
    flags.DEFINE_bool("sweep_scale", True, "Train Tables 4, 7 and 8 at the profile's smaller "
                      f"sweep scale ({_quick_sweep_sizes()}; profiles.py); "
                      "--nosweep_scale trains them at the main scale of the other tables.")


def _quick_sweep_sizes() -> str:
    """The quick profile's sweep sizes for the flag help, e.g. "quick: EndoVis 96x120, 2000
    steps"."""
    from ssl_pose import config
    from ssl_pose.reproduction.profiles import QUICK, SWEEP, get_profile

    sweep = get_profile(QUICK).dataset(config.ENDOVIS, SWEEP)
    return f"quick: EndoVis {sweep.input_size[0]}x{sweep.input_size[1]}, {sweep.iterations} steps"


def parse_tables(value: str | None) -> list[int]:
    """``"all"`` -> 1..12; ``"N"`` -> [N]; UsageError otherwise."""
    from ssl_pose.reproduction.tables import TABLE_NUMBERS

    if value is None:
        raise app.UsageError("give --table=N (1..12) or --table=all")
    if value == "all":
        return list(TABLE_NUMBERS)
    try:
        number = int(value)
    except ValueError:
        number = None
    if number not in TABLE_NUMBERS:
        raise app.UsageError(f"--table={value}: expected 1..12 or 'all'")
    return [number]


def data_config(profile_name: str, data_root, endovis_root, rmit_root, endovis_labels,
                sweep_scale: bool = True):
    """The DataConfig of the data flags; UsageError for folders given to a synthetic profile
    or missing folders. ``sweep_scale`` False: the profile's sweep runs at its main scale."""
    from ssl_pose.reproduction.profiles import get_profile
    from ssl_pose.reproduction.runs import DataConfig

    try:
        profile = get_profile(profile_name)
    except ValueError as e:
        raise app.UsageError(str(e)) from None
    if not sweep_scale:
        profile = profile.without_sweep()
    if data_root is not None:
        endovis_root = endovis_root or os.path.join(data_root, "endovis")
        rmit_root = rmit_root or os.path.join(data_root, "rmit")
    given = [p for p in (endovis_root, rmit_root, endovis_labels) if p is not None]
    if given and not profile.real_data:
        raise app.UsageError(f"profile {profile.name!r} runs on the synthetic stand-in; use "
                             "--profile=paper with data folders (README.md, 'Paper tables')")
    for name, path in (("endovis_root", endovis_root), ("rmit_root", rmit_root),
                       ("endovis_labels", endovis_labels)):
        if path is not None and not os.path.isdir(path):
            raise app.UsageError(f"--{name}: {path} is not a folder (layouts: data/README.md)")
    return DataConfig(profile, endovis_root, endovis_labels, rmit_root)


def table1_result(rows, sources):
    """Table 1's rows (experiments.table1.Table1Row) as a TableResult, for its LaTeX file."""
    from experiments import table1
    from ssl_pose.reproduction.render import Column, Panel, TableResult

    columns = tuple(Column(f"{table1.COLUMN_TITLES[d]} {'training' if s == 'train' else 'testing'}",
                           ("labelled", "total")) for d, s in table1.COLUMNS)
    sequences = sorted({r.sequence for r in rows if r.sequence != table1.TOTAL})
    labels = [f"Seq {s}" for s in sequences] + [table1.TOTAL]
    cells = {(r.dataset, r.split, r.sequence): r for r in rows}
    ours, paper = {}, {}
    for i, sequence in enumerate(sequences + [table1.TOTAL]):
        for j, (dataset, split) in enumerate(table1.COLUMNS):
            r = cells.get((dataset, split, sequence))
            if r is None:
                continue
            if r.labelled is not None:
                ours[(i, j)] = (r.labelled, r.total)
            if r.paper_labelled is not None:
                paper[(i, j)] = (r.paper_labelled, r.paper_total)
    header = [f"Data ({d}): {src}" for d, src in sources.items()]
    return TableResult(1, "labelled / total frames per sequence", header,
                       [Panel("", "", tuple(labels), columns, ours, paper)])


def make_table1(data, results_dir: str) -> str:
    """Table 1 through experiments.table1 (md, csv, json) plus table1.tex; returns the
    Markdown."""
    from experiments import table1
    from ssl_pose import config
    from ssl_pose.reproduction.render import to_latex

    if data.profile.real_data and not (data.endovis_root or data.endovis_labels) \
            or data.profile.real_data and not data.rmit_root:
        raise ValueError(f"profile {data.profile.name!r} counts the real data: give the EndoVis "
                         "labels (--endovis_labels or a root) and --rmit_root (or --data_root)")
    synthetic = data.profile.synthetic_profile or "paper"
    endo, endo_summaries, endo_source = table1.load_endovis(
        data.endovis_labels, data.endovis_root, synthetic)
    rm, rm_summaries, rm_source = table1.load_rmit(data.rmit_root, synthetic)
    summaries = endo_summaries + rm_summaries
    for summary in summaries:
        summary.log()
    rows = table1.build_table1(endo, rm)
    sources = {config.ENDOVIS: endo_source, config.RMIT: rm_source}
    out = os.path.join(results_dir, "table1")
    markdown = table1.write_outputs(rows, sources, summaries, out)
    with open(os.path.join(out, "table1.tex"), "w", encoding="utf-8") as f:
        f.write(to_latex(table1_result(rows, sources)))
    return markdown


def check_results_dir(path: str) -> None:
    """UsageError unless ``path`` is a folder this process can write in, or can be made."""
    from ssl_pose import run_lock

    if os.path.exists(path) and not os.path.isdir(path):
        raise app.UsageError(f"--results_dir={path} exists and is not a folder")
    try:
        run_lock.check_writable(path)
    except run_lock.RunDirError as e:
        raise app.UsageError(f"--results_dir={path}: {e}") from None


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    numbers = parse_tables(FLAGS.table)
    check_results_dir(FLAGS.results_dir)
    data = data_config(FLAGS.profile, FLAGS.data_root, FLAGS.endovis_root, FLAGS.rmit_root,
                       FLAGS.endovis_labels, sweep_scale=FLAGS.sweep_scale)
    from ssl_pose.reproduction import render
    from ssl_pose.reproduction.runs import CommandError, Runner
    from ssl_pose.reproduction.tables import TableBuilder, get_table

    try:
        builder = TableBuilder(Runner(FLAGS.results_dir, data, force=FLAGS.force))
    except ValueError as e:  # an environment the training commands refuse
        raise app.UsageError(str(e)) from None
    failures = []
    for number in numbers:
        print(f"=== Table {number} (profile {data.profile.name}) ===", flush=True)
        try:
            if number == 1:
                print(make_table1(data, FLAGS.results_dir), flush=True)
                continue
            result = builder.build(get_table(number))
            paths = render.write_table(result, os.path.join(FLAGS.results_dir, f"table{number}"))
        except (CommandError, ValueError, KeyError, OSError) as e:
            failures.append(number)
            print(f"error: Table {number}: {e}", file=sys.stderr, flush=True)
            continue
        print(render.to_markdown(result))
        print("written: " + ", ".join(paths.values()), flush=True)
    if failures:
        print(f"error: tables not made: {', '.join(map(str, failures))} (messages above)",
              file=sys.stderr)
        return 1
    return 0


def run():
    define_flags()
    cli.run(main)


if __name__ == "__main__":
    run()
