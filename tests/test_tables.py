"""Paper tables: published numbers, cache keys, the cached runner, renderers, and every table's
smoke path end to end (train -> evaluate -> render) through the real commands.

The end-to-end tests share one results folder for the session, so a run serves every table
that needs it (as with ``--table=all``); their runner runs the commands in this interpreter
(``Runner(in_process=True)``). The runner's child processes, as ``python -m experiments.tables``
starts them, are checked with the stand-in interpreter (``fake_python``): their command lines,
exit statuses and outputs. By default the sweep tables (2, 4, 7, 8) are checked on two rows of
Table 2 and the rows / columns whose runs other tables train anyway;
``SSL_POSE_FULL_TABLE_TESTS=1`` runs them whole.
"""
import csv
import dataclasses
import io
import json
import os
import re
import subprocess
import sys

import pytest

from ssl_pose import hardware, run_lock
from ssl_pose.reproduction import paper_numbers as pn
from ssl_pose.reproduction import profiles, render, runs, tables


# --- published numbers ---------------------------------------------------------------------

@pytest.mark.parametrize("number, row, column, expected", [
    (1, "Seq 1", ("endovis", "train", "labelled"), 210),
    (1, "Seq 3", ("rmit", "test", "total"), 276),
    (1, "Seq 4", ("rmit", "train", "labelled"), None),
    (1, "Total", ("endovis", "test", "total"), 4495),
    (2, "U-Net + augmentation", ("Shaft", "mae"), 5.9),
    (2, "U-Net + heavy augmentation + attention + dropout + noisy labels + rlrelu",
     ("Avr", "mae"), 3.93),
    (2, "U-Net + heavy augmentation + attention + L2 regularization", ("Tip 2", "mae"), 4.98),
    (3, "Tip1", ("DAU-Net-64-3", "precision"), 96),
    (3, "End", (pn.DU, "rmse"), 4.68),
    (3, "Avr", (pn.DU, "recall"), 94.3),
    (4, "Random Swap", ("map_mse",), 0.002288),
    (4, "Dilated Conv", ("map_mse",), 0.003029),
    (5, "Left Clasper", ("unseen", "recall"), 83.5),
    (5, "Avr", ("seen", "rmse"), 4.06),
    (5, "Right Clasper", ("unseen", "f1"), 74.7),
    (6, "Right Clasper", ("unseen", "f1"), 74.7),
    (6, "End", ("unseen", "rmse"), 7.70),
    (7, "VAT (ε = 0.1)", ("map_mse",), 0.002295),
    (7, "Mean teacher (ξ = 1)", ("map_mse",), 0.002428),
    (8, "Head", ("unseen", "Pseudo-labeling", "f1"), 81.3),
    (8, "Head", ("unseen", "Pseudo-labeling", "rmse"), 4.89),
    (8, "Shaft", ("unseen", "Mean Teacher", "rmse"), 9.48),
    (8, "Avr", ("seen", "VAT", "f1"), 98.8),
    (9, "Shaft", (pn.DU, "rmse"), 8.63),
    (9, "Avr", ("Supervised", "f1"), 82.0),
    (9, "Right Clasper", ("Pseudo-labeling", "rmse"), 5.39),
    (10, "Avr", (pn.DU, "precision"), 96.9),
    (10, "Shaft", ("DAU-Net-32-3", "rmse"), 3.83),
    (11, "End", ("seen", "recall"), 99.7),
    (11, "Left Clasper", ("seen", "precision"), 92.5),
    (12, "Left Clasper", ("unseen", "recall"), 99.6),
    (12, "Avr", ("unseen", "f1"), 79.5),
])
def test_paper_numbers_equal_the_tex(number, row, column, expected):
    assert pn.paper_table(number).value(row, column) == expected


def test_paper_table_shapes_and_errors():
    assert [len(pn.paper_table(n).rows) for n in range(1, 13)] == [7, 8, 5, 5, 6, 6, 6, 6, 6,
                                                                   4, 6, 6]
    assert len(pn.TABLE8.columns) == 12
    with pytest.raises(KeyError, match="no row 'Wrist'"):
        pn.TABLE5.value("Wrist", ("seen", "f1"))
    with pytest.raises(ValueError, match="no Table 13"):
        pn.paper_table(13)
    with pytest.raises(ValueError, match="3 numbers for 2 columns"):
        pn.PaperTable(99, "x", (("a",), ("b",)), {"r": (1, 2, 3)})


def test_table1_numbers_agree_with_experiments_table1():
    from experiments import table1

    for (dataset, split), seqs in table1.PAPER_TABLE1.items():
        for seq, (labelled, total) in seqs.items():
            assert pn.TABLE1.value(f"Seq {seq}", (dataset, split, "labelled")) == labelled
            assert pn.TABLE1.value(f"Seq {seq}", (dataset, split, "total")) == total


def test_every_layout_cell_has_a_published_number():
    for table in tables.TABLES.values():
        for row in table.rows:
            for col in (c for c in table.columns if not c.ours_only):
                for metric in col.metrics or row.metrics:
                    key = col.paper_column + row.paper_column + (metric,)
                    assert table.paper.value(row.paper_row or row.title, key) is not None


def test_sweep_tables_keep_the_papers_row_order():
    for number in (2, 4, 7):
        assert [r.title for r in tables.get_table(number).rows] == list(
            pn.paper_table(number).rows)


# Table 4, by the paper's description of its steps: (row, the row it builds on, the model
# settings that step changes as {name: (before, after)}, the augmentation ops it adds / removes
# as (stage, op) pairs). The first row is RMIT's setup on EndoVis's geometric augmentation.
_PAPER_COLOUR_STAGE = {(3, op) for op in (
    "brightness", "contrast", "saturation", "histogram_equalization", "blur", "gaussian_noise",
    "pepper", "salt", "speckle", "random_erasing", "none")}
_T4_STEPS = (
    ("Dilated Conv", "30% dropout", {"dilation": (1, 2)}, set(), set()),
    ("10% dropout", "30% dropout", {"dropout": (0.3, 0.1)}, set(), _PAPER_COLOUR_STAGE),
    ("Random Swap", "10% dropout", {}, {(2, "random_swap")}, set()),
    ("Elastic Disp.", "Random Swap", {}, {(2, "elastic")}, {(2, "random_swap")}),
)
# The train command's values for EndoVis when a flag is not passed (the paper's).
_ENDOVIS_TRAIN_DEFAULTS = {"dropout": 0.1, "dilation": 1, "augment": "endovis"}


def _t4_rows(tmp_path):
    """Table 4 row title -> (train flags with the command's defaults filled in, {(stage, op)})."""
    from ssl_pose.data import augment
    data = runs.DataConfig(profiles.get_profile("quick"))
    out = {}
    for row in tables.get_table(4).rows:
        flags = dict(_ENDOVIS_TRAIN_DEFAULTS)
        flags.update(runs.resolve(row.run, data, str(tmp_path)).train_flags)
        del flags["model_dir"]
        ops = {(n, op) for n, stage in enumerate(augment.policy_stages(flags.pop("augment")), 1)
               for op in stage}
        out[row.title] = flags, ops
    return out


def test_table4_rows_change_only_what_the_papers_step_names(tmp_path):
    rows = _t4_rows(tmp_path)
    assert len(rows) == 5
    for title, base, changes, added, removed in _T4_STEPS:
        flags, ops = rows[title]
        base_flags, base_ops = rows[base]
        differing = {k for k in flags.keys() | base_flags.keys()
                     if flags.get(k) != base_flags.get(k)}
        assert differing == set(changes), title
        for name, (before, after) in changes.items():
            assert (base_flags[name], flags[name]) == (before, after), (title, name)
        assert (ops - base_ops, base_ops - ops) == (added, removed), title
    flags, ops = rows["30% dropout"]
    assert flags["dropout"] == 0.3 and flags["dilation"] == 1
    # EndoVis's geometric augmentation (rotation by 20 degrees) with RMIT's colour stage.
    assert {op for n, op in ops if n == 2} == {"translate", "rotate20", "none", "swap_sides"}
    assert {op for n, op in ops if n == 1} == {"none", "hflip", "vflip"}
    assert {(n, op) for n, op in ops if n == 3} == _PAPER_COLOUR_STAGE


def test_table4_note_lists_each_rows_settings_and_op_lists(tmp_path):
    rows = _t4_rows(tmp_path)
    notes = [n for n in tables.get_table(4).notes if n.split(":")[0] in rows]
    assert [n.split(":")[0] for n in notes] == list(rows)
    for note in notes:
        flags, ops = rows[note.split(":")[0]]
        assert f": dropout {flags['dropout']:g}, dilation {flags['dilation']};" in note
        listed = {(int(n), re.sub(r" \(.*?\)", "", op))
                  for n, body in re.findall(r"stage (\d) one of \{(.*?)\}", note)
                  for op in re.sub(r"\(.*?\)", lambda m: m[0].replace(",", ";"), body)
                  .split(", ")}
        assert listed == ops, note


# --- profiles and cache keys -----------------------------------------------------------------

def test_profiles_sizes():
    paper = profiles.get_profile("paper")
    assert paper.real_data and paper.dataset("endovis").input_size == (256, 320)
    assert paper.dataset("rmit").train_flags("DAU-Net-32-3", crops=True)["input_height"] == 128
    assert paper.dataset("rmit").train_flags("DAU-Net-64-3")["base_features"] == 64
    assert paper.dataset("endovis").iterations == 50_000
    assert profiles.get_profile("smoke").dataset("endovis").model_name("DAU-Net-64-3") == \
        "DAU-Net-4-3"
    with pytest.raises(ValueError, match="unknown profile 'huge'"):
        profiles.get_profile("huge")
    with pytest.raises(ValueError, match="unknown scale 'tiny'"):
        paper.dataset("endovis", "tiny")


def test_sweep_scale_trains_smaller_at_quick_and_shares_the_model_elsewhere(tmp_path):
    quick = profiles.get_profile("quick")
    main, sweep = quick.dataset("endovis"), quick.dataset("endovis", "sweep")
    assert sweep.input_size[0] * sweep.input_size[1] < main.input_size[0] * main.input_size[1]
    assert sweep.iterations < main.iterations
    assert quick.dataset("rmit", "sweep") == quick.dataset("rmit")  # no RMIT sweep table
    main_run = runs.run("baseline", "endovis")
    sweep_run = runs.run("baseline", "endovis", scale="sweep")
    q = runs.DataConfig(quick)
    resolved = runs.resolve(sweep_run, q, str(tmp_path))
    assert resolved.key.startswith("endovis-supervised-sweep-baseline-")
    assert (resolved.train_flags["input_height"], resolved.train_flags["input_width"]) == \
        sweep.input_size
    assert resolved.train_flags["iterations"] == sweep.iterations
    assert resolved.digest != runs.resolve(main_run, q, str(tmp_path)).digest
    paper = runs.DataConfig(profiles.get_profile("paper"), str(tmp_path))
    assert runs.resolve(sweep_run, paper, str(tmp_path)).key == \
        runs.resolve(main_run, paper, str(tmp_path)).key
    unswept = runs.DataConfig(quick.without_sweep())
    assert runs.resolve(sweep_run, unswept, str(tmp_path)).key == \
        runs.resolve(main_run, q, str(tmp_path)).key
    with pytest.raises(ValueError, match="unknown scale 'big'"):
        runs.run("x", "endovis", scale="big")


def test_sweep_tables_use_the_sweep_scale_and_their_own_teacher():
    for number in (4, 7, 8):
        assert {r.scale for r in tables.get_table(number).runs()} == {"sweep"}, number
    teachers = {r.teacher for n in (7, 8) for r in tables.get_table(n).runs() if r.teacher}
    assert teachers == {tables.SWEEP_SUPERVISED}
    for number in (3, 5, 6, 9, 10, 11, 12):
        assert {r.scale for r in tables.get_table(number).runs()} == {"main"}, number


def _smoke_data():
    return runs.DataConfig(profiles.get_profile("smoke"))


def test_cache_key_is_stable_and_follows_every_setting(tmp_path):
    base = runs.run("v", "endovis", settings={"model.dropout": 0.3})
    a = runs.resolve(base, _smoke_data(), str(tmp_path))
    assert a.key == runs.resolve(runs.run("v", "endovis", settings={"model.dropout": 0.3}),
                                 _smoke_data(), str(tmp_path)).key
    assert a.key.startswith("endovis-supervised-v-") and len(a.digest) == runs.HASH_LENGTH
    assert a.directory == os.path.join(str(tmp_path), "runs", a.key)
    changed = [
        runs.resolve(runs.run("v", "endovis", settings={"model.dropout": 0.1}), _smoke_data(),
                     str(tmp_path)),
        runs.resolve(runs.run("v", "endovis", "vat", settings={"model.dropout": 0.3}),
                     _smoke_data(), str(tmp_path)),
        runs.resolve(base, runs.DataConfig(profiles.get_profile("quick")), str(tmp_path)),
        runs.resolve(base, runs.DataConfig(profiles.get_profile("paper"), str(tmp_path)),
                     str(tmp_path)),
    ]
    assert len({a.digest} | {c.digest for c in changed}) == 5
    assert a.train_flags["dropout"] == 0.3 and a.train_flags["model_dir"] == a.directory


def test_pseudo_label_key_follows_its_teacher(tmp_path):
    teacher = runs.run("t", "endovis")
    other = runs.run("t", "endovis", settings={"model.dropout": 0.2})
    pl = runs.resolve(runs.run("p", "endovis", "pseudo_label", teacher=teacher), _smoke_data(),
                      str(tmp_path))
    pl2 = runs.resolve(runs.run("p", "endovis", "pseudo_label", teacher=other), _smoke_data(),
                       str(tmp_path))
    assert pl.digest != pl2.digest
    assert pl.pseudo_label_flags["checkpoint"] == pl.teacher.directory
    assert pl.train_flags["pseudo_label_dir"] == pl.pseudo_label_flags["output"]
    with pytest.raises(ValueError, match="teacher run is given exactly when"):
        runs.run("p", "endovis", "pseudo_label")


def test_same_settings_under_another_name_reuse_the_folder(tmp_path):
    first = runs.resolve(runs.run("a", "rmit"), _smoke_data(), str(tmp_path))
    os.makedirs(first.directory)
    second = runs.resolve(runs.run("b", "rmit"), _smoke_data(), str(tmp_path))
    assert second.directory == first.directory


# Train commands (and so cache keys) of two smoke runs as the runner gave them when runs
# named train flags directly; settings given as typed field overrides must not change them.
SMOKE_TRAIN_ARGV = {
    "rmit-supervised-l2-ff735e097aa5": [
        "--dataset=rmit", "--method=supervised", "--profile=smoke", "--base_features=4",
        "--depth=3", "--input_height=32", "--input_width=32", "--iterations=3",
        "--batch_size=5", "--precision=float32", "--checkpoint_every=3", "--rmit_crops=true",
        "--activation=relu", "--attention=true", "--augment=rmit_heavy", "--dropout=0.0",
        "--joints=Tip1,Tip2,Shaft", "--l2=0.0001", "--label_noise=0.0"],
    "endovis-vat-eps0.1-7a67613b30ef": [
        "--dataset=endovis", "--method=vat", "--profile=smoke", "--base_features=4",
        "--depth=3", "--input_height=32", "--input_width=40", "--iterations=3",
        "--batch_size=5", "--precision=float32", "--checkpoint_every=3", "--vat_epsilon=0.1"],
}


def test_table_runs_keep_their_train_commands_and_keys(tmp_path):
    specs = (dict(tables.T2_VARIANTS)["U-Net + heavy augmentation + attention + L2 "
                                      "regularization"], tables.VAT_EPS[0.1])
    for spec, (key, argv) in zip(specs, SMOKE_TRAIN_ARGV.items()):
        resolved = runs.resolve(spec, _smoke_data(), str(tmp_path))
        assert resolved.key == key
        assert runs.command_argv(runs.TRAIN_MODULE, resolved.train_flags, "py") == [
            "py", "-m", "experiments.train", *argv, f"--model_dir={resolved.directory}"]


# --- the runner with stand-in commands ---------------------------------------------------------

def test_runner_caches_steps_and_force_retrains(tmp_path, fake_python):
    python, calls = fake_python
    spec = runs.run("v", "endovis")
    runner = runs.Runner(str(tmp_path / "res"), _smoke_data(), python=python)
    first = runner.evaluate(spec, runs.EvalSpec("paper"))
    assert first["map_mse"] == 0.0125
    assert [c[0] for c in calls()] == ["experiments.train", "experiments.evaluate"]
    runs.Runner(str(tmp_path / "res"), _smoke_data(), python=python).evaluate(spec)
    assert len(calls()) == 2  # both steps reused from their markers
    runner.evaluate(spec, runs.EvalSpec("original"))
    assert calls()[-1][1]["metric_rule"] == "original" and len(calls()) == 3
    forced = runs.Runner(str(tmp_path / "res"), _smoke_data(), force=True, python=python)
    forced.evaluate(spec)
    forced.evaluate(spec)  # forced once per runner, then cached
    assert [c[0] for c in calls()[3:]] == ["experiments.train", "experiments.evaluate"]
    train = calls()[3][1]
    assert train["base_features"] == "4" and train["input_height"] == "32"
    assert train["profile"] == "smoke" and train["iterations"] == "3"


def test_a_run_whose_settings_hold_a_list_is_reused(tmp_path, fake_python):
    """Table 2's and 10's runs train on some joints: a tuple, which their markers store as a
    JSON list."""
    python, calls = fake_python
    spec = runs.run("j", "rmit", settings={"data.joints": ("Tip1", "Tip2", "Shaft")})
    runs.Runner(str(tmp_path / "res"), _smoke_data(), python=python).evaluate(spec)
    assert [c[0] for c in calls()] == ["experiments.train", "experiments.evaluate"]
    runner = runs.Runner(str(tmp_path / "res"), _smoke_data(), python=python)
    runner.evaluate(spec)
    assert len(calls()) == 2
    assert [s.reused for s in runner.steps[runner.resolve(spec).key]] == [True, True]


def test_pseudo_labels_of_an_earlier_teacher_training_are_made_again(tmp_path, fake_python,
                                                                     capsys):
    python, calls = fake_python
    teacher = runs.run("t", "endovis")
    student = runs.run("p", "endovis", "pseudo_label", teacher=teacher)
    results = str(tmp_path / "res")
    resolved = runs.Runner(results, _smoke_data(), python=python).train(student)
    sentinel = os.path.join(resolved.directory, "ckpt-3.index")
    open(sentinel, "w").close()  # a checkpoint of the student trained on the old labels
    runs.Runner(results, _smoke_data(), python=python).train(student)
    assert len(calls()) == 3 and os.path.exists(sentinel)  # all reused
    runs.Runner(results, _smoke_data(), force=True, python=python).train(teacher)
    capsys.readouterr()
    runs.Runner(results, _smoke_data(), python=python).train(student)
    assert f"[stale] {resolved.key}: its pseudo labels are of another training of its " \
           f"teacher {resolved.teacher.key}" in capsys.readouterr().out
    assert [c[0] for c in calls()[3:]] == ["experiments.train", "experiments.pseudo_label",
                                           "experiments.train"]
    assert calls()[5][1]["method"] == "pseudo_label" and not os.path.exists(sentinel)


def test_a_reused_step_reports_the_commit_that_ran_it(tmp_path, fake_python, monkeypatch):
    python, _ = fake_python
    spec = runs.run("v", "endovis")
    monkeypatch.setattr(runs, "git_commit", lambda: "c0ffee1")
    runs.Runner(str(tmp_path / "res"), _smoke_data(), python=python).evaluate(spec)
    monkeypatch.setattr(runs, "git_commit", lambda: "beef002")
    runner = runs.Runner(str(tmp_path / "res"), _smoke_data(), python=python)
    runner.evaluate(spec, runs.EvalSpec("original"))
    steps = runner.steps[runner.resolve(spec).key]
    assert [(s.step, s.reused, s.git_commit) for s in steps] == [
        ("training", True, "c0ffee1"), ("evaluation (eval-original)", False, "beef002")]
    # The table header names the code of the steps it reused.
    monkeypatch.setattr(tables, "git_commit", lambda: "beef002")
    records = [{"steps": [dataclasses.asdict(s) for s in steps], "teacher_steps": []}]
    header = tables.TableBuilder(runner)._header(tables.get_table(6), records)
    assert header[-2:] == [
        "Code: commit beef002.", "Reused from the cache, some steps ran with other code: "
        "c0ffee1 (1 step); --force runs them again with this code."]


def test_force_refuses_a_run_folder_a_live_training_holds(tmp_path, fake_python):
    python, calls = fake_python
    spec = runs.run("v", "endovis")
    resolved = runs.Runner(str(tmp_path / "res"), _smoke_data(), python=python).train(spec)
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; from ssl_pose.run_lock import RunLock; "
        f"lock = RunLock({resolved.directory!r}); lock.acquire(); print('held', flush=True); "
        "time.sleep(60)")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "held\n"
        forced = runs.Runner(str(tmp_path / "res"), _smoke_data(), force=True, python=python)
        with pytest.raises(run_lock.RunLockedError, match="is in use by a training run"):
            forced.train(spec)
    finally:
        holder.kill()
        holder.wait()
    assert os.path.exists(os.path.join(resolved.directory, runs.TRAIN_MARKER))
    assert len(calls()) == 1


def test_runner_names_the_failing_command(tmp_path, fake_python, monkeypatch):
    python, _ = fake_python
    monkeypatch.setenv("FAKE_FAIL", "experiments.train")
    runner = runs.Runner(str(tmp_path / "res"), _smoke_data(), python=python)
    with pytest.raises(runs.CommandError, match=r"training of run endovis-supervised-v-\w+ "
                                                r"failed with exit code 3.*-m experiments.train"):
        runner.train(runs.run("v", "endovis"))
    assert not os.path.exists(os.path.join(runner.resolve(runs.run("v", "endovis")).directory,
                                           runs.TRAIN_MARKER))


def test_table_layout_from_metrics(tmp_path, fake_python):
    python, calls = fake_python
    builder = tables.TableBuilder(runs.Runner(str(tmp_path / "res"), _smoke_data(),
                                              python=python))
    result = builder.build(tables.get_table(9))
    assert [p.title for p in result.panels] == [tables.RULE_TITLES["paper"],
                                                tables.RULE_TITLES["original"]]
    panel = result.panels[0]
    assert panel.rows == ("Left Clasper", "Right Clasper", "Head", "Shaft", "End", "Avr")
    assert [c.title for c in panel.columns] == ["Supervised", "Pseudo-labeling", pn.DU]
    assert panel.ours[(2, 0)] == pytest.approx((30.0, 4.0))  # Head: f1 0.3 -> 30 %, rmse 4
    assert panel.ours[(5, 1)] == pytest.approx((30.0, 4.0))  # Avr: mean of 10..50 %, 2..6 px
    assert (5, 2) not in panel.ours and panel.paper[(5, 2)] == (83.3, 6.96)
    modules = [c[0] for c in calls()]
    assert modules.count("experiments.pseudo_label") == 1
    assert modules.count("experiments.train") == 2  # supervised teacher + pseudo-labelling
    pl_train = [c[1] for c in calls() if c[1].get("method") == "pseudo_label"][0]
    assert pl_train["pseudo_label_dir"].endswith("pseudo_labels")
    table5 = builder.build(tables.get_table(5))
    assert table5.panels[1].ours[(0, 0)] == pytest.approx((25.0,))  # original rule: 0.25
    # Table 5 under both parses: the same trained model evaluated twice more.
    assert [p.title for p in table5.panels] == [
        f"{tables.RULE_TITLES[rule]}; parse: {parse}"
        for parse in ("paper", "extended") for rule in ("paper", "original")]
    # The table's own note, what each parse is, then what its evaluate flag changes.
    assert [n[:40] for n in table5.notes] == [
        tables.ORIGINAL_RULE_NOTE[:40], "EndoVis instruments are formed by the pa",
        "The 'parse: extended' panels parse the s", "Post-processing without the TV-gated hig"]
    table5_evals = [c[1] for c in calls() if c[0] == "experiments.evaluate"
                    and c[1].get("tv_boost") == "false"]
    assert {e["checkpoint"] for e in table5_evals} == {table5.runs[0]["directory"]}
    assert sorted((e["metric_rule"], e["parse"]) for e in table5_evals) == [
        ("original", "extended"), ("original", "paper"), ("paper", "extended"),
        ("paper", "paper")]
    assert [c[1]["parse"] for c in calls() if c[0] == "experiments.pseudo_label"] == ["paper"]
    assert not any("parse" in n for n in builder.build(tables.get_table(3)).notes)  # RMIT
    assert tables.get_table(4).subset(rows=["Random Swap"]).runs() == [
        tables.SWEEP_SUPERVISED]


def test_sweep_and_rmit_layouts_from_metrics(tmp_path, fake_python):
    python, calls = fake_python
    builder = tables.TableBuilder(runs.Runner(str(tmp_path / "res"), _smoke_data(),
                                              python=python))
    table2 = builder.build(tables.get_table(2)).panels[0]
    assert [c.title for c in table2.columns] == [
        "Shaft", "Tip 1", "Tip 2", "Avr", "Shaft, TPs only", "Tip 1, TPs only",
        "Tip 2, TPs only", "Avr, TPs only"]
    assert [c.metrics for c in table2.columns] == [("mae",)] * 4 + [("mae_tp",)] * 4
    # Shaft, Tip1, Tip2 are joints 2, 0, 1: MAE 3, 1, 2 px; Avr their mean (End left out);
    # the TP-only MAE beside it: 12, 10, 11, Avr 11; the paper has only the first four.
    assert [table2.ours[(0, j)][0] for j in range(8)] == pytest.approx(
        [3.0, 1.0, 2.0, 2.0, 12.0, 10.0, 11.0, 11.0])
    assert [table2.paper[(0, j)] for j in range(8)] == [(5.9,), (7.12,), (5.57,), (6.2,)] + \
        [(None,)] * 4
    train = [c[1] for c in calls() if c[0] == "experiments.train"]
    assert len(train) == 8 and all(t["rmit_crops"] == "true" for t in train)
    assert {(t["input_height"], t["input_width"]) for t in train} == {("32", "32")}
    assert [t["activation"] for t in train][-2:] == ["lrelu", "rlrelu"]
    assert all(c[1]["rmit_crops"] == "true" for c in calls() if c[0] == "experiments.evaluate")
    table10 = builder.build(tables.get_table(10)).panels[0]
    assert table10.rows == ("Tip1", "Tip2", "Shaft", "Avr")
    assert table10.ours[(3, 0)] == pytest.approx((50.0, 100.0, 3.0))  # rmse mean of 2, 3, 4
    table4 = builder.build(tables.get_table(4)).panels[0]
    assert [table4.ours[(i, 0)] for i in range(5)] == [(0.0125,)] * 5
    assert table4.paper[(3, 0)] == (0.002288,)


def test_the_evaluate_command_defines_every_flag_the_tables_pass():
    from absl import flags

    from experiments import evaluate

    evaluate.define_flags()  # removed after the test (conftest)
    defined = set(flags.FLAGS)
    builder_flags = {"dataset", "checkpoint", "output_dir", "metric_rule", runs.PARSE_FLAG,
                     "input_height", "input_width", runs.CROPS_FLAG, "joints", "profile",
                     "data_root", "endovis_labels"}
    table_flags = {name for n in range(2, 13) for name, _ in tables.get_table(n).eval_flags}
    assert table_flags == {"tv_boost"}
    assert builder_flags | table_flags <= defined, sorted((builder_flags | table_flags) - defined)


# --- renderers --------------------------------------------------------------------------------

def _tiny_table():
    panel = render.Panel(
        "rule A", "Joint", ("Tip", "Avr"),
        (render.Column("Ours", ("precision", "rmse")),
         render.Column("Du et al.", ("precision", "rmse"), published_only=True)),
        {(0, 0): (95.25, 4.444), (1, 0): (float("nan"), 3.0)},
        {(0, 0): (96.0, 4.4), (1, 0): (97.5, 3.25), (0, 1): (99.13, 5.26), (1, 1): (94.3, 4.87)})
    return render.TableResult(3, "Tiny & small", ["Profile smoke.", "SYNTHETIC data."], [panel],
                              ["A 50% note."])


def test_markdown():
    assert render.to_markdown(_tiny_table()) == "\n".join([
        "# Table 3: Tiny & small", "",
        "- Profile smoke.", "- SYNTHETIC data.", "",
        "## rule A", "",
        "Cells: precision / rmse.", "",
        "| Joint | Ours | paper | Du et al. (published) |",
        "|---|---|---|---|",
        "| Tip | 95.2 / 4.44 | 96 / 4.4 | 99.13 / 5.26 |",
        "| Avr | - / 3.00 | 97.5 / 3.25 | 94.3 / 4.87 |",
        "",
        "Notes:", "", "- A 50% note.", ""])


def test_csv():
    rows = list(csv.reader(io.StringIO(render.to_csv(_tiny_table()))))
    assert rows[0] == list(render.CSV_FIELDS)
    assert rows[1] == ["3", "rule A", "Tip", "Ours", "precision", "95.25", "96"]
    assert rows[3] == ["3", "rule A", "Tip", "Du et al.", "precision", "", "99.13"]
    assert rows[5] == ["3", "rule A", "Avr", "Ours", "precision", "", "97.5"]
    assert len(rows) == 1 + 2 * 2 * 2


def test_latex_booktabs():
    tex = render.to_latex(_tiny_table())
    assert r"\begin{tabular}{lccc}" in tex
    assert r"\toprule" in tex and r"\midrule" in tex and r"\bottomrule" in tex
    assert r" & \multicolumn{2}{c}{Ours} & Du et al. (published) \\" in tex
    assert r"\cmidrule(lr){2-3}" in tex
    assert r"Joint & ours & paper & published \\" in tex
    assert r"Tip & 95.2 / 4.44 & 96 / 4.4 & 99.13 / 5.26 \\" in tex
    assert r"\caption{Table 3: Tiny \& small. Profile smoke. SYNTHETIC data.}" in tex
    assert render.latex_escape("VAT (ε = 1) 30% a_b") == r"VAT ($\epsilon$ = 1) 30\% a\_b"


def test_json_and_files(tmp_path):
    paths = render.write_table(_tiny_table(), str(tmp_path))
    assert sorted(os.path.basename(p) for p in paths.values()) == [
        "table3.csv", "table3.json", "table3.md", "table3.tex"]
    doc = json.loads(open(paths["json"]).read())
    cell = doc["panels"][0]["cells"][2]
    assert cell == {"row": "Avr", "column": "Ours", "ours": {"precision": None, "rmse": 3.0},
                    "paper": {"precision": 97.5, "rmse": 3.25}}
    assert doc["panels"][0]["cells"][1]["ours"] is None  # published only


# --- end to end through the real commands (smoke profile) -----------------------------------------

FULL = os.environ.get("SSL_POSE_FULL_TABLE_TESTS") == "1"
# Rows / columns checked by default: those whose runs other tables need anyway.
SUBSETS = {} if FULL else {
    2: {"rows": ["U-Net + augmentation",
                 "U-Net + heavy augmentation + attention + dropout + noisy labels + rlrelu"]},
    4: {"rows": ["Random Swap"]},
    7: {"rows": ["Pseudo-labeling"]},
    8: {"columns": ["Seq 1-4 (seen) Pseudo-labeling", "Seq 5-6 (unseen) Pseudo-labeling"]},
}


@pytest.fixture(scope="module")
def e2e(synthetic_data_dir, tmp_path_factory):
    """One results folder and an in-process builder for every end-to-end test (runs are
    shared)."""
    old = os.environ.get("SSL_POSE_DATA_DIR")
    os.environ["SSL_POSE_DATA_DIR"] = synthetic_data_dir
    results = str(tmp_path_factory.mktemp("results"))
    builder = tables.TableBuilder(runs.Runner(results, _smoke_data(), in_process=True))
    yield results, builder
    if old is None:
        os.environ.pop("SSL_POSE_DATA_DIR", None)
    else:
        os.environ["SSL_POSE_DATA_DIR"] = old


def _check_outputs(result, definition, directory):
    number = definition.number
    paths = render.write_table(result, directory)
    doc = json.loads(open(paths["json"]).read())
    assert doc["table"] == number
    assert any("Profile smoke" in h for h in doc["header"])
    assert any("SYNTHETIC" in h for h in doc["header"])
    assert len(doc["panels"]) == len(definition.evaluations())
    for panel in doc["panels"]:
        assert panel["rows"] == [r.title for r in definition.rows]
        assert [c["title"] for c in panel["columns"]] == [c.title for c in definition.columns]
        for cell in panel["cells"]:
            assert cell["paper"] is not None
            column = next(c for c in definition.columns if c.title == cell["column"])
            if column.published_only:
                assert cell["ours"] is None
            else:
                assert set(cell["ours"]) == set(column.metrics or definition.rows[0].metrics)
    assert [r["key"] for r in doc["runs"]] == [
        runs.resolve(spec, _smoke_data(), os.path.dirname(directory)).key
        for spec in definition.runs()]
    for record in doc["runs"]:
        assert record["git_commit"] and record["settings"]["profile"] == "smoke"
        assert {s["step"] for s in record["steps"]} >= {"training"}
        assert record["metrics"] and record["wall_time_s"] >= 0
        assert os.path.isfile(os.path.join(record["directory"], runs.TRAIN_MARKER))
    markdown = open(paths["md"]).read()
    assert markdown.startswith(f"# Table {number}: ")
    assert "SYNTHETIC" in markdown and "paper" in markdown
    assert r"\bottomrule" in open(paths["tex"]).read()
    n_values = sum(len(c.metrics or definition.rows[0].metrics) for c in definition.columns)
    lines = open(paths["csv"]).read().splitlines()
    assert len(lines) == 1 + len(definition.evaluations()) * len(definition.rows) * n_values
    return doc


@pytest.mark.slow
@pytest.mark.parametrize("number", range(2, 13))
def test_table_end_to_end(number, e2e):
    results, builder = e2e
    definition = tables.get_table(number).subset(**SUBSETS.get(number, {}))
    # A run trained by an earlier table of this module (Table 6's by Table 5) is reused: its
    # one training step says so; a run this table trains says it was not.
    trained_before = {resolved.key: os.path.isfile(os.path.join(resolved.directory,
                                                                runs.TRAIN_MARKER))
                      for resolved in (runs.resolve(spec, _smoke_data(), results)
                                       for spec in definition.runs())}
    result = builder.build(definition)
    doc = _check_outputs(result, definition, os.path.join(results, f"table{number}"))
    for record in doc["runs"]:
        folders = sorted(record["metrics"])
        assert [f.split("-")[1] for f in folders] == sorted(
            rule for rule, _ in definition.evaluations()), folders
        training = [(s["reused"], s["wall_time_s"] > 0) for s in record["steps"]
                    if s["step"] == "training"]
        assert training == [(trained_before[record["key"]], True)], record["key"]


def test_three_point_tables_train_on_the_three_points(tmp_path):
    # Tables 2 and 10 are RMIT's 3-point annotation: trained and evaluated on tip1, tip2, shaft.
    for spec in [tables.RMIT_32] + [spec for _, spec in tables.T2_VARIANTS]:
        assert runs.resolve(spec, _smoke_data(), str(tmp_path)).train_flags["joints"] == \
            ("Tip1", "Tip2", "Shaft")
    assert "3-point annotation" in tables.get_table(10).notes[0]
    assert "joints" not in runs.resolve(tables.RMIT_64, _smoke_data(), str(tmp_path)).train_flags


@pytest.mark.slow
def test_tables_command_table1_and_cached_table6(e2e, synthetic_data_dir, run_command,
                                                run_in_process):
    """Table 1 in this process, Table 6 in a child process as a user runs it, its run
    trained and evaluated already (by the end-to-end test of Table 6, or here)."""
    results, builder = e2e
    builder.build(tables.get_table(6))
    env = {"SSL_POSE_DATA_DIR": synthetic_data_dir, "TF_CPP_MIN_LOG_LEVEL": "2"}
    for number, run in ((1, run_in_process), (6, run_command)):
        proc = run("tables", f"--table={number}", "--profile=smoke", f"--results_dir={results}",
                   env=env)
        assert f"# Table {number}" in proc.stdout
        for suffix in ("md", "csv", "tex", "json"):
            assert os.path.isfile(os.path.join(results, f"table{number}",
                                               f"table{number}.{suffix}"))
    assert "[cache] training of endovis-supervised-baseline-" in proc.stdout
    assert "[run]" not in proc.stdout


def test_tables_command_rejects_bad_flags(run_in_process, tmp_path):
    proc = run_in_process("tables", "--table=13", expect_ok=False)
    assert proc.returncode != 0 and "--table=13: expected 1..12 or 'all'" in proc.stderr
    a_file = tmp_path / "results"
    a_file.write_text("not a folder")
    proc = run_in_process("tables", "--table=all", "--profile=smoke",
                          f"--results_dir={a_file}", expect_ok=False)
    assert proc.returncode == 1 and proc.stderr.strip().splitlines()[0] == (
        f"experiments.tables: --results_dir={a_file} exists and is not a folder"), proc.stderr
    assert a_file.read_text() == "not a folder"
    proc = run_in_process("tables", "--table=3", "--profile=smoke", "--rmit_root=/nonexistent",
                          expect_ok=False)
    assert proc.returncode != 0 and "runs on the synthetic stand-in" in proc.stderr


def test_nosweep_scale_trains_the_sweep_tables_at_the_main_scale():
    from experiments.tables import data_config

    swept = data_config("quick", None, None, None, None).profile
    unswept = data_config("quick", None, None, None, None, sweep_scale=False).profile
    assert swept.dataset("endovis", "sweep") != swept.dataset("endovis")
    assert unswept.dataset("endovis", "sweep") == unswept.dataset("endovis")


def test_paper_profile_needs_the_real_data(tmp_path):
    from experiments.tables import data_config

    with pytest.raises(ValueError, match="no rmit folder was given: pass --data_root"):
        runs.DataConfig(profiles.get_profile("paper")).check({"rmit"})
    (tmp_path / "endovis").mkdir()
    (tmp_path / "rmit").mkdir()
    data = data_config("paper", str(tmp_path), None, None, None)
    assert data.endovis_root == str(tmp_path / "endovis")
    assert data.flags("rmit") == {"data_root": str(tmp_path / "rmit")}
    assert data.description("rmit") == f"RMIT data at {tmp_path / 'rmit'}"
    data.check({"endovis", "rmit"})


def test_a_stand_in_given_as_real_data_is_labelled_synthetic(smoke_rmit_root, tmp_path):
    data = runs.DataConfig(profiles.get_profile("paper"), rmit_root=smoke_rmit_root)
    assert data.is_synthetic("rmit")
    assert data.description("rmit") == (f"SYNTHETIC stand-in (profile smoke, seed 0) at "
                                        f"{smoke_rmit_root}")
    assert not runs.DataConfig(profiles.get_profile("paper"),
                               rmit_root=str(tmp_path)).is_synthetic("rmit")


def test_header_names_the_sweep_scale_and_its_sizes(tmp_path):
    def header(profile, number):
        data = runs.DataConfig(profiles.get_profile(profile),
                               **({"endovis_root": str(tmp_path)} if profile == "paper" else {}))
        return tables.TableBuilder(runs.Runner(str(tmp_path), data))._header(
            tables.get_table(number), [])

    quick = profiles.get_profile("quick")
    (h, w), (mh, mw) = (quick.dataset("endovis", s).input_size for s in ("sweep", "main"))
    table7 = header("quick", 7)
    assert (f"Profile quick, endovis: DAU-Net-64-3 trained as DAU-Net-16-4; {h}x{w} inputs; "
            f"{quick.dataset('endovis', 'sweep').iterations} iterations of batch 5; "
            f"{hardware.resolve_precision('auto')}.") in table7
    sweep = [line for line in table7 if line.startswith("Sweep scale:")]
    assert len(sweep) == 1 and "6 models" in sweep[0]
    assert f"({mh}x{mw} inputs, {quick.dataset('endovis').iterations} iterations)" in sweep[0]
    assert not any(h.startswith("Sweep scale:") for h in header("quick", 9))
    assert not any(h.startswith("Sweep scale:") for h in header("paper", 7))


def test_header_names_the_runs_that_train_in_another_precision(tmp_path, monkeypatch):
    """On a CPU with native bfloat16 the quick profile trains in mixed_bfloat16, but VAT in
    float32."""
    monkeypatch.setattr(profiles, "resolve_precision", lambda p: "mixed_bfloat16")
    runner = runs.Runner(str(tmp_path), runs.DataConfig(profiles.get_profile("quick")))
    (line,) = [h for h in tables.TableBuilder(runner)._header(tables.get_table(7), [])
               if h.startswith("Profile quick, endovis")]
    assert line.endswith("; mixed_bfloat16; eps1, eps0.1, eps10 in float32."), line
