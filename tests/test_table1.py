"""Table 1: counts from the data beside the paper's, rendered to Markdown / CSV / JSON."""
import csv
import json
import os

import pytest

from experiments import table1
from ssl_pose.data import endovis, layout, rmit


def write_rmit(root, sizes):
    """Sequence -> (n_lines, unannotated line indices) as RMIT text files."""
    for sequence, (n, unannotated) in sizes.items():
        with open(layout.rmit_annotation_file(str(root), sequence), "w") as f:
            for k in range(n):
                nums = "-1 " * 8 if k in unannotated else "10 20 11 21 12 22 13 23"
                f.write(f"f{k:04d}.png {nums.strip()}\n")


PAPER_RMIT = {1: (402, set()), 2: (222, set()), 3: (547, set(range(9, 15)) | set(range(299, 309)))}


@pytest.fixture(scope="module")
def real_endovis(endovis_labels_dir):
    return {s: endovis.load_endovis_split(endovis_labels_dir, s)[0] for s in ("train", "test")}


def test_real_endovis_cells_equal_the_paper(real_endovis):
    rows = table1.build_table1(real_endovis, None)
    endo = [r for r in rows if r.dataset == "endovis"]
    assert len(endo) == 4 + 1 + 6 + 1
    assert all(r.matches_paper for r in endo)
    total = {r.split: (r.labelled, r.total) for r in endo if r.sequence == "Total"}
    assert total == {"train": (940, 4479), "test": (910, 4495)}
    rm = [r for r in rows if r.dataset == "rmit"]
    assert all(r.labelled is None for r in rm) and rm[-1].paper_total == 588
    md = table1.render_markdown(rows, {"endovis": "labels from X"})
    assert "| **Seq 5** | --- | 301 / 1500 (paper: 301 / 1500) | --- | --- |" in md
    assert "| **Total** | 940 / 4479 (paper: 940 / 4479) | 910 / 4495 (paper: 910 / 4495) |" in md
    assert "- 12 of 12 cells equal the paper's." in md


def test_latex_has_the_markdown_cells_with_differences_in_bold():
    rows = [table1.Table1Row("endovis", "train", "1", 210, 1107, 210, 1107),
            table1.Table1Row("endovis", "train", table1.TOTAL, 211, 1107, 210, 1107)]
    tex = table1.render_latex(rows, {"endovis": "labels_v2"})
    assert "Seq 1 & 210 / 1107 (paper: 210 / 1107) & --- & --- & --- \\\\" in tex
    assert "Total & \\textbf{211 / 1107 (paper: 210 / 1107)} & --- & --- & --- \\\\" in tex
    assert "EndoVis: labels\\_v2; 1 of 2 cells equal the paper's." in tex
    assert tex.count("\\begin{tabular}{lcccc}") == 1 and tex.rstrip().endswith("\\end{table}")


def test_rmit_from_text_files_of_the_paper_sizes(tmp_path):
    write_rmit(tmp_path, PAPER_RMIT)
    rm = {s: rmit.load_rmit_split(str(tmp_path), s)[0] for s in ("train", "test")}
    rows = [r for r in table1.build_table1(None, rm) if r.dataset == "rmit"]
    assert [(r.sequence, r.labelled, r.total) for r in rows] == [
        (1, 201, 201), (2, 111, 111), (3, 265, 271), ("Total", 577, 583),
        (1, 201, 201), (2, 111, 111), (3, 266, 276), ("Total", 578, 588)]
    assert all(r.matches_paper for r in rows)


def test_differing_cells_are_bold_and_counted(tmp_path):
    write_rmit(tmp_path, {1: (10, {0}), 2: (4, set()), 3: (6, set())})
    rm = {s: rmit.load_rmit_split(str(tmp_path), s)[0] for s in ("train", "test")}
    rows = table1.build_table1(None, rm)
    md = table1.render_markdown(rows, {"rmit": "data at Y"})
    # seq1: 9 labelled -> train the first 4 labelled plus the leading -1 line.
    assert "**4 / 5 (paper: 201 / 201)**" in md and "**5 / 5 (paper: 201 / 201)**" in md
    assert "- 0 of 8 cells equal the paper's." in md


@pytest.mark.slow
def test_cli_writes_md_csv_json_with_sources(tmp_path, endovis_labels_dir, run_command):
    os.makedirs(tmp_path / "rmit")
    write_rmit(tmp_path / "rmit", PAPER_RMIT)
    out = tmp_path / "out"
    result = run_command("table1", f"--endovis_labels={endovis_labels_dir}",
                         f"--rmit_root={tmp_path / 'rmit'}", f"--output_dir={out}")
    assert f"- EndoVis: labels from {endovis_labels_dir}" in result.stdout
    assert "- 20 of 20 cells equal the paper's." in result.stdout
    assert "SYNTHETIC" not in result.stdout
    assert (out / "table1.md").read_text() in result.stdout
    assert ("Total & 940 / 4479 (paper: 940 / 4479) & 910 / 4495 (paper: 910 / 4495) & "
            in (out / "table1.tex").read_text())
    with open(out / "table1.csv") as f:
        rows = list(csv.DictReader(f))
    assert (len(rows) == 12 + 8 and rows[0]["labelled"] == "210"
            and rows[0]["matches_paper"] == "True")
    doc = json.loads((out / "table1.json").read_text())
    assert doc["rows"][-1] == {"dataset": "rmit", "split": "test", "sequence": "Total",
                               "labelled": 578, "total": 588, "paper_labelled": 578,
                               "paper_total": 588, "matches_paper": True}
    quirks = doc["quirks"][f"EndoVis test labels from {endovis_labels_dir}"]
    assert quirks["idless_assigned"] == 202


@pytest.mark.slow
def test_cli_error_on_missing_rmit_root(tmp_path, endovis_labels_dir, run_command):
    result = run_command("table1", f"--endovis_labels={endovis_labels_dir}",
                         f"--rmit_root={tmp_path / 'none'}", f"--output_dir={tmp_path / 'out'}",
                         expect_ok=False)
    assert result.returncode == 1
    assert "error: RMIT root" in result.stderr and "data/README.md" in result.stderr


def test_synthetic_stand_in_is_the_default_and_named(synthetic_data_dir, monkeypatch):
    from ssl_pose.data.synthetic import ENDOVIS_SIZES, RMIT_SIZES

    monkeypatch.setenv("SSL_POSE_DATA_DIR", synthetic_data_dir)
    endo, _, endo_source = table1.load_endovis(synthetic_profile="smoke")
    rm, _, rm_source = table1.load_rmit(synthetic_profile="smoke")
    assert endo_source.startswith("SYNTHETIC stand-in (profile smoke, seed 0)")
    assert synthetic_data_dir in endo_source
    assert rm_source.startswith("SYNTHETIC stand-in (profile smoke, seed 0)")
    rows = table1.build_table1(endo, rm)
    cells = {(r.dataset, r.split, r.sequence): (r.labelled, r.total) for r in rows}
    for split, sizes in ENDOVIS_SIZES["smoke"].items():
        for sequence, (frames, labelled) in sizes.items():
            assert cells[("endovis", split, sequence)] == (labelled, frames)
    # RMIT smoke sequence 3: 8 lines, one unannotated line in each half -> 3 / 4 and 3 / 4.
    assert RMIT_SIZES["smoke"][3] == (8, 1, 1)
    assert cells[("rmit", "train", 3)] == (3, 4) and cells[("rmit", "test", 3)] == (3, 4)
    # A flag-given root holding the stand-in is named synthetic too.
    root = os.path.join(synthetic_data_dir, "synthetic", "rmit-smoke")
    assert table1.load_rmit(root)[2] == (f"SYNTHETIC stand-in (profile smoke, seed 0) at "
                                         f"{root}, not the real data")
    md = table1.render_markdown(rows, {"endovis": endo_source, "rmit": rm_source})
    assert md.count("SYNTHETIC") == 2
