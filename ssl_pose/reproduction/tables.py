"""The paper's Tables 2-12, each defined declaratively: its runs, evaluations and layout.

A table is a grid of :class:`Axis` rows x columns. Each cell takes its coordinates from its
row and its column: the run (a ``RunSpec``), the test-sequence group ("seen" = EndoVis test
sequences 1-4, "unseen" = 5-6, "all"), the joint, the metrics, and where the paper's number
sits in ``paper_numbers``. Every run is evaluated with the table's metric rules and instrument
parses (one panel per pair; every table uses the paper's parse, Table 5 also the extended
one); Tables 4 and 7 read the test-set map MSE (metrics.json "map_mse"). Adding a variant to
a sweep table is one line (a row with its run).

Interpretations of the paper (its text is the source; where it is silent, the choice is named):

- Table 2: eight cumulative variants on RMIT bounding-box crops (128 x 128 at the paper
  profile), DAU-Net-32-3, 3 points (tips and shaft). Its number is the MAE over every
  annotated joint (metrics.json "mae"): the paper says the ground-truth box rules out false
  detections, so no joint is left out; the MAE over the TPs (within 15 px, "mae_tp") is shown
  beside it in columns of its own, which the paper does not have. "U-Net +
  augmentation" is the geometric policy without attention, with ReLU, no dropout and no label
  noise; "+ dropout" is 30% (the paper's RMIT rate) and replaces L2; the L2 weight is not in
  the paper (``T2_L2``); activations are ReLU until the "lrelu" / "rlrelu" rows.
- Tables 4, 7, 8 train their models at the profile's sweep scale (``profiles``): at the quick
  profile smaller than the other tables' models, since these tables train many; their
  pseudo-labelling teacher is Table 4's "Random Swap" run at that scale. At the paper profile
  the sweep scale is the main one, and Table 8's pseudo-labelling is Tables 11 and 12's.
- Table 4: the paper's cumulative story, each row changing from the one it builds on only
  what the paper says that step changed (``T4_SETTINGS_NOTES`` lists every row's settings).
  "30% dropout" is "the exact setup from the previous section" (RMIT's: 30% dropout, its
  colour and noise augmentations) on EndoVis's geometric augmentation (rotation by 20
  degrees, not RMIT's 10: the paper's EndoVis list; the later steps change no geometric op),
  without random swapping, which comes later; "Dilated Conv" adds dilation 2; "10% dropout"
  builds on "30% dropout" (the dilation "does not improve"), lowers dropout to 10% and, in
  the same step of the paper, removes the colour augmentations; "Random Swap" adds random
  swapping (the EndoVis policy: the supervised EndoVis baseline of Tables 5, 6, 9, here at
  the sweep scale); "Elastic Disp." replaces random swapping by elastic displacement.
- Table 8 uses VAT eps = 0.1 and mean teacher xi = 0.1, the settings the paper picked from
  Table 7 by test-set loss; we do not re-select them from our Table 7.
- Table 10: DAU-Net-32-3 trained end to end on full RMIT frames on the 3 points (tip1, tip2,
  shaft; ``--joints``), evaluated on them at T = 15 px; its "Avr" is the mean over those three.
  Table 2's crops are trained and evaluated on the same 3 points.
- "Avr" is always the mean of the table's per-joint values (as the paper's tables and
  ``ssl_pose.metrics.summarize``).

Checkpoints: every table reports each run's final checkpoint. The paper chose the checkpoints of
Tables 4 and 7 by test-set loss (docs/method.md section 6); those tables say so.
"""
from __future__ import annotations

import collections
import dataclasses
import math

from ssl_pose import config
from ssl_pose.reproduction import paper_numbers as pn
from ssl_pose.reproduction.profiles import MAIN, SWEEP
from ssl_pose.reproduction.render import Column, Panel, TableResult
from ssl_pose.reproduction.runs import EvalSpec, Runner, RunSpec, StepRecord, git_commit, run

ENDOVIS, RMIT = config.ENDOVIS, config.RMIT
D64, D32 = "DAU-Net-64-3", "DAU-Net-32-3"
MEAN = "Avr"  # a joint coordinate meaning "the mean over the table's joints"
PERCENT_METRICS = ("precision", "recall", "f1")
PRF1 = ("precision", "recall", "f1", "rmse")
PR_RMSE = ("precision", "recall", "rmse")
F1_RMSE = ("f1", "rmse")
RULE_TITLES = {
    "paper": "metric rule: paper (docs/method.md section 8)",
    "original": "metric rule: original (the original code's evaluate.py)",
}
FINAL_CHECKPOINT = "Checkpoint: the final one of each run (not selected by test-set loss)."
TEST_LOSS_NOTE = ("The paper chose this table's checkpoints by test-set loss; ours are the final "
                  "checkpoints (docs/method.md section 6).")
ORIGINAL_RULE_NOTE = ("The paper's metric rule does not reproduce the numbers the original code "
                      "computed (docs/method.md section 8); both are shown.")
PARSE_TITLES = {"paper": "parse: paper", "extended": "parse: extended"}
PARSE_NOTES = {
    "paper": "EndoVis instruments are formed by the paper's parse: limbs chained through "
             "shared joints, each candidate joint in at most one instrument, at most two "
             "instruments per frame (the most confident).",
    "extended": "The 'parse: extended' panels parse the same model's output with the extended "
                "parse: touching instruments may share a joint, instruments are extended "
                "through them, and a lone joint is kept as an instrument (evaluate "
                "--parse=extended).",
}


@dataclasses.dataclass(frozen=True)
class Axis:
    """A row or a column of a table; the coordinates it gives its cells (None: the other
    axis gives them).

    Attributes:
      title: the label printed.
      run: the RunSpec of the cells.
      group: test-sequence group of metrics.json ("seen", "unseen", "all").
      joint: joint name of metrics.json (``config`` spelling), or MEAN.
      metrics: metric names of each cell ("precision", "recall", "f1", "rmse", "mae",
        "map_mse").
      paper_row: the paper table's row name (rows; default: title).
      paper_column: the paper table's column key prefix (columns; the metric completes it).
      published_only: a column of published numbers only (Du et al.).
      ours_only: a column of our numbers only, which the paper's table does not have.
    """

    title: str
    run: RunSpec | None = None
    group: str | None = None
    joint: str | None = None
    metrics: tuple[str, ...] | None = None
    paper_row: str | None = None
    paper_column: tuple[str, ...] = ()
    published_only: bool = False
    ours_only: bool = False


@dataclasses.dataclass(frozen=True)
class TableDef:
    """A paper table: rows x columns of Axes, evaluated with each of ``rules`` under each of
    ``parses`` (``PostprocessSettings.parse``; one panel per pair, see ``evaluations``).

    ``eval_flags``: extra evaluate flags of every evaluation (tests/test_tables.py checks that
    the evaluate command defines them), and ``eval_flag_notes`` what they change. Printed under
    the table: ``notes``, then what each parse is (``parse_notes``), then ``eval_flag_notes``.
    """

    number: int
    title: str
    row_header: str
    rows: tuple[Axis, ...]
    columns: tuple[Axis, ...]
    rules: tuple[str, ...] = ("paper",)
    parses: tuple[str, ...] = ("paper",)
    eval_flags: tuple[tuple[str, object], ...] = ()
    eval_flag_notes: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()

    @property
    def paper(self) -> pn.PaperTable:
        return pn.paper_table(self.number)

    def evaluations(self) -> list[tuple[str, str]]:
        """(metric rule, parse) of each panel, in order: every rule of the first parse, then of
        the next."""
        return [(rule, parse) for parse in self.parses for rule in self.rules]

    def panel_title(self, rule: str, parse: str) -> str:
        """The panel's title: its rule and parse, each named when the table has several."""
        parts = ([RULE_TITLES[rule]] if len(self.rules) > 1 else []) + (
            [PARSE_TITLES[parse]] if len(self.parses) > 1 else [])
        return "; ".join(parts)

    def parse_notes(self) -> list[str]:
        """What each of the table's parses is, for tables of EndoVis runs (RMIT has one
        instrument per frame and no parse)."""
        if all(r.dataset != ENDOVIS for r in self.runs()):
            return []
        return [PARSE_NOTES[p] for p in self.parses]

    def runs(self) -> list[RunSpec]:
        """The table's runs, each once, in order of appearance."""
        out = []
        for axis in self.rows + self.columns:
            if axis.run is not None and axis.run not in out:
                out.append(axis.run)
        return out

    def subset(self, rows=None, columns=None) -> "TableDef":
        """The table restricted to the rows / columns titled in ``rows`` / ``columns`` (None:
        all), in the table's order; ValueError naming unknown titles."""
        def pick(axes, titles):
            if titles is None:
                return axes
            unknown = set(titles) - {a.title for a in axes}
            if unknown:
                raise ValueError(f"Table {self.number} has no row / column {sorted(unknown)}; "
                                 f"expected some of {[a.title for a in axes]}")
            return tuple(a for a in axes if a.title in titles)

        return dataclasses.replace(self, rows=pick(self.rows, rows),
                                   columns=pick(self.columns, columns))

    def joints(self) -> list[str]:
        joints = [a.joint for a in self.rows + self.columns if a.joint not in (None, MEAN)]
        return list(dict.fromkeys(joints))


def _joint_rows(dataset: str, names: tuple[str, ...] | None = None) -> tuple[Axis, ...]:
    """One row per joint (the paper's spelling) and the "Avr" row."""
    spec = config.get_spec(dataset)
    printed = {"LeftClasper": "Left Clasper", "RightClasper": "Right Clasper"}
    joints = names or spec.joint_names
    return tuple(Axis(printed.get(j, j), joint=j) for j in joints) + (Axis("Avr", joint=MEAN),)


# --- runs ---------------------------------------------------------------------------------
# The supervised EndoVis baseline (the paper's final EndoVis setup): Tables 5, 6, 9, and the
# teacher of the pseudo-labelling of Tables 9, 11, 12.
ENDOVIS_SUPERVISED = run("baseline", ENDOVIS)
PSEUDO_LABELLING = run("tv-confident", ENDOVIS, "pseudo_label", teacher=ENDOVIS_SUPERVISED)
# Tables 4, 7 and 8 train many models each, so their runs use the profile's sweep scale
# (profiles.py; at the paper profile it is the main scale and the models are shared). Their
# own supervised baseline is Table 4's "Random Swap" row and the pseudo-labelling teacher.
SWEEP_SUPERVISED = run("baseline", ENDOVIS, scale=SWEEP)
SWEEP_PSEUDO_LABELLING = run("tv-confident", ENDOVIS, "pseudo_label", teacher=SWEEP_SUPERVISED,
                             scale=SWEEP)
# VAT trains in float32. The original finite-difference power method (--vat_power_method=
# original) needs it: its step xi = 1e-6 is below the resolution of bfloat16 / float16 inputs.
# The default exact method also holds under mixed_bfloat16 (tests/test_vat.py); whether it
# trains faster there has not been measured since (README, "Quick-profile results").
VAT_EPS = {eps: run(f"eps{eps:g}", ENDOVIS, "vat", scale=SWEEP,
                    settings={"vat.epsilon": eps, "loop.precision": "float32"})
           for eps in (1.0, 0.1, 10.0)}
MEAN_TEACHER_XI = {xi: run(f"xi{xi:g}", ENDOVIS, "mean_teacher", scale=SWEEP,
                           settings={"mean_teacher.consistency": xi})
                   for xi in (1.0, 0.1)}
RMIT_64 = run("dau-net-64-3", RMIT, model=D64)
THREE_POINTS = ("Tip1", "Tip2", "Shaft")  # RMIT's 3-point annotation (Tables 2 and 10)
RMIT_32 = run("dau-net-32-3-3pt", RMIT, model=D32, settings={"data.joints": THREE_POINTS})

T2_L2 = 1e-4  # the paper does not give its L2 weight
_T2 = dict(dataset=RMIT, model=D32, crops=True)


def _t2(name: str, augment: str, activation: str, dropout: float, label_noise: float,
        attention: bool = True, l2: float | None = None) -> RunSpec:
    """A Table 2 run: RMIT crops on the 3 points with these settings (``l2``: None leaves the
    default)."""
    settings = {"data.joints": THREE_POINTS, "data.augment": augment,
                "model.activation": activation, "model.dropout": dropout,
                "data.label_noise": label_noise, "model.attention": attention}
    if l2 is not None:
        settings["model.l2"] = l2
    return run(name, **_T2, settings=settings)


T2_VARIANTS = (  # (the paper's row name, its run); each line lists every setting it changes
    ("U-Net + augmentation", _t2("unet-aug", "geometric", "relu", 0.0, 0.0, attention=False)),
    ("U-Net + augmentation + attention", _t2("attention", "geometric", "relu", 0.0, 0.0)),
    ("U-Net + heavy augmentation + attention", _t2("heavy-aug", "rmit_heavy", "relu", 0.0, 0.0)),
    ("U-Net + heavy augmentation + attention + L2 regularization",
     _t2("l2", "rmit_heavy", "relu", 0.0, 0.0, l2=T2_L2)),
    ("U-Net + heavy augmentation + attention + dropout",
     _t2("dropout", "rmit_heavy", "relu", 0.3, 0.0)),
    ("U-Net + heavy augmentation + attention + dropout + noisy labels",
     _t2("noisy-labels", "rmit_heavy", "relu", 0.3, 0.01)),
    ("U-Net + heavy augmentation + attention + dropout + noisy labels + lrelu",
     _t2("lrelu", "rmit_heavy", "lrelu", 0.3, 0.01)),
    ("U-Net + heavy augmentation + attention + dropout + noisy labels + rlrelu",
     _t2("rlrelu", "rmit_heavy", "rlrelu", 0.3, 0.01)),
)
_T4 = dict(dataset=ENDOVIS, scale=SWEEP)
T4_VARIANTS = (  # the augmentation policies are ssl_pose/data/augment/policies.py's
    ("30% dropout", run("dropout30", **_T4, settings={"model.dropout": 0.3,
                                                      "data.augment": "endovis_heavy"})),
    ("Dilated Conv", run("dilated", **_T4, settings={
        "model.dropout": 0.3, "data.augment": "endovis_heavy", "model.dilation": 2})),
    ("10% dropout", run("dropout10", **_T4, settings={
        "model.dropout": 0.1, "data.augment": "endovis_no_random_swap"})),
    ("Random Swap", SWEEP_SUPERVISED),
    ("Elastic Disp.", run("elastic", **_T4, settings={"data.augment": "endovis_elastic"})),
)
# Table 4's note: each row's settings and its policy's op lists, one choice per stage
# (tests/test_tables.py checks them against T4_VARIANTS and the policies).
_T4_FLIPS = "stage 1 one of {none, hflip, vflip}"
_T4_GEOMETRIC = ("translate (shift in [-5, 4] px), rotate20 (angle in [-20, 19] degrees), none, "
                 "swap_sides")
_T4_COLOUR = ("stage 3 one of {brightness, contrast, saturation, histogram_equalization, blur, "
              "gaussian_noise, pepper, salt, speckle, random_erasing, none}")
T4_SETTINGS_NOTES = (
    f"30% dropout: dropout 0.3, dilation 1; policy endovis_heavy: {_T4_FLIPS}, stage 2 one of "
    f"{{{_T4_GEOMETRIC}}}, {_T4_COLOUR}.",
    f"Dilated Conv: dropout 0.3, dilation 2; policy endovis_heavy: {_T4_FLIPS}, stage 2 one of "
    f"{{{_T4_GEOMETRIC}}}, {_T4_COLOUR}.",
    f"10% dropout: dropout 0.1, dilation 1; policy endovis_no_random_swap: {_T4_FLIPS}, "
    f"stage 2 one of {{{_T4_GEOMETRIC}}}.",
    f"Random Swap: dropout 0.1, dilation 1; policy endovis: {_T4_FLIPS}, stage 2 one of "
    f"{{{_T4_GEOMETRIC}, random_swap}}.",
    f"Elastic Disp.: dropout 0.1, dilation 1; policy endovis_elastic: {_T4_FLIPS}, stage 2 one "
    f"of {{{_T4_GEOMETRIC}, elastic}}.",
)
T7_VARIANTS = (
    ("VAT (ε = 1)", VAT_EPS[1.0]),
    ("VAT (ε = 0.1)", VAT_EPS[0.1]),
    ("VAT (ε = 10)", VAT_EPS[10.0]),
    ("Pseudo-labeling", SWEEP_PSEUDO_LABELLING),
    ("Mean teacher (ξ = 1)", MEAN_TEACHER_XI[1.0]),
    ("Mean teacher (ξ = 0.1)", MEAN_TEACHER_XI[0.1]),
)
_GROUP_TITLES = {"seen": "Seq 1-4 (seen)", "unseen": "Seq 5-6 (unseen)", "all": "All"}


def _metric_columns(run_spec, groups, metrics=PRF1) -> tuple[Axis, ...]:
    """One column per (group, metric): Tables 5, 6, 11, 12."""
    names = {"precision": "Precision", "recall": "Recall", "f1": "F1-score",
             "rmse": "Pixel error (RMSE)"}
    return tuple(Axis(f"{_GROUP_TITLES[g]} {names[m]}", run=run_spec, group=g, metrics=(m,),
                      paper_column=(g,)) for g in groups for m in metrics)


def _mse_table(number, title, variants, notes) -> TableDef:
    rows = tuple(Axis(name, run=spec) for name, spec in variants)
    return TableDef(number, title, "Experiment", rows,
                    (Axis("Avr. loss (test-set MSE)", metrics=("map_mse",)),),
                    notes=(TEST_LOSS_NOTE,) + notes)


_TABLE5_TV_FLAG = (("tv_boost", False),)
_T2_JOINTS = (("Shaft", "Shaft"), ("Tip 1", "Tip1"), ("Tip 2", "Tip2"), ("Avr", MEAN))

TABLES: dict[int, TableDef] = {t.number: t for t in (
    TableDef(
        2, "RMIT bounding-box crops, DAU-Net-32-3, 3 points: pixel error (MAE)", "Variant",
        tuple(Axis(name, run=spec) for name, spec in T2_VARIANTS),
        tuple(Axis(title, group="all", joint=joint, metrics=("mae",), paper_column=(title,))
              for title, joint in _T2_JOINTS)
        + tuple(Axis(f"{title}, TPs only", group="all", joint=joint, metrics=("mae_tp",),
                     ours_only=True) for title, joint in _T2_JOINTS),
        notes=("Mean absolute error in original-frame pixels over every annotated joint of the "
               "crops (the ground-truth box excludes false detections), as the paper's.",
               "The 'TPs only' columns: the same over the joints within T = 15 px; the paper "
               "has no such columns.",
               f"The L2 weight is not in the paper; {T2_L2:g} is used.")),
    TableDef(
        3, "RMIT end to end, DAU-Net-64-3 vs Du et al., T = 15 px", "Joint",
        _joint_rows(RMIT),
        (Axis(D64, run=RMIT_64, group="all", metrics=PR_RMSE, paper_column=(D64,)),
         Axis(pn.DU, metrics=PR_RMSE, paper_column=(pn.DU,), published_only=True)),
        notes=("Pixel error is the RMSE of the detected joints, original-frame pixels.",)),
    _mse_table(4, "EndoVis, DAU-Net-64-3: test-set MSE of the regularisation and augmentation "
               "variants", T4_VARIANTS,
               ("Cumulative: each row changes one step of the paper's from the row it builds "
                "on (Dilated Conv and 10% dropout on 30% dropout, the next rows on their "
                "predecessor); 'Random Swap' is the supervised baseline (at the sweep scale: "
                "the teacher of Tables 7 and 8's pseudo-labelling).",) + T4_SETTINGS_NOTES),
    TableDef(
        5, "EndoVis supervised baseline, seen and unseen instruments", "Keypoint",
        _joint_rows(ENDOVIS), _metric_columns(ENDOVIS_SUPERVISED, ("seen", "unseen")),
        rules=("paper", "original"), parses=("paper", "extended"),
        eval_flags=_TABLE5_TV_FLAG,
        eval_flag_notes=("Post-processing without the TV-gated high-boost of the connection "
                         "maps.",),
        notes=(ORIGINAL_RULE_NOTE,)),
    TableDef(
        6, "EndoVis supervised baseline, unseen instruments, TV-gated post-processing",
        "Keypoint", _joint_rows(ENDOVIS), _metric_columns(ENDOVIS_SUPERVISED, ("unseen",)),
        rules=("paper", "original"),
        notes=("Connection maps are high-boosted when the frame's TV is in the uncertain band "
               "(700, 1000), scaled to the input size.", ORIGINAL_RULE_NOTE)),
    _mse_table(7, "EndoVis semi-supervised methods: test-set MSE", T7_VARIANTS,
               ("The paper: 'Test set loss is used to only find the better performing "
                "hyperparameters but not to compare algorithms.'",)),
    TableDef(
        8, "EndoVis semi-supervised methods: F1 / RMSE, seen and unseen", "Keypoint",
        _joint_rows(ENDOVIS),
        tuple(Axis(f"{_GROUP_TITLES[g]} {name}", run=spec, group=g, metrics=F1_RMSE,
                   paper_column=(g, name))
              for g in ("seen", "unseen")
              for name, spec in (("VAT", VAT_EPS[0.1]),
                                 ("Pseudo-labeling", SWEEP_PSEUDO_LABELLING),
                                 ("Mean Teacher", MEAN_TEACHER_XI[0.1]))),
        rules=("paper", "original"),
        notes=("VAT eps = 0.1 and mean teacher xi = 0.1: the paper's choices from Table 7 "
               "(made by test-set loss), not re-selected from ours.", ORIGINAL_RULE_NOTE)),
    TableDef(
        9, "EndoVis all sequences: supervised, pseudo-labelling, Du et al.", "Keypoint",
        _joint_rows(ENDOVIS),
        (Axis("Supervised", run=ENDOVIS_SUPERVISED, group="all", metrics=F1_RMSE,
              paper_column=("Supervised",)),
         Axis("Pseudo-labeling", run=PSEUDO_LABELLING, group="all", metrics=F1_RMSE,
              paper_column=("Pseudo-labeling",)),
         Axis(pn.DU, metrics=F1_RMSE, paper_column=(pn.DU,), published_only=True)),
        rules=("paper", "original"), notes=(ORIGINAL_RULE_NOTE,)),
    TableDef(
        10, "RMIT, 3 points, DAU-Net-32-3 vs Du et al., T = 15 px", "Joint",
        _joint_rows(RMIT, ("Tip1", "Tip2", "Shaft")),
        (Axis(D32, run=RMIT_32, group="all", metrics=PR_RMSE, paper_column=(D32,)),
         Axis(pn.DU, metrics=PR_RMSE, paper_column=(pn.DU,), published_only=True)),
        notes=("Trained end to end on full frames with RMIT's 3-point annotation (tip1, tip2, "
               "shaft: --joints) and evaluated on those points.",)),
    TableDef(
        11, "EndoVis pseudo-labelling, seen instruments", "Keypoint", _joint_rows(ENDOVIS),
        _metric_columns(PSEUDO_LABELLING, ("seen",)), rules=("paper", "original"),
        notes=(ORIGINAL_RULE_NOTE,)),
    TableDef(
        12, "EndoVis pseudo-labelling, unseen instruments", "Keypoint", _joint_rows(ENDOVIS),
        _metric_columns(PSEUDO_LABELLING, ("unseen",)), rules=("paper", "original"),
        notes=(ORIGINAL_RULE_NOTE,)),
)}
TABLE_NUMBERS = tuple(range(1, 13))


def get_table(number: int) -> TableDef:
    """The definition of Table ``number`` (2..12); ValueError otherwise (Table 1 counts
    frames and is made by ``experiments.table1``)."""
    if number not in TABLES:
        raise ValueError(f"no table definition {number}; expected 2..12 (Table 1: "
                         "python -m experiments.table1)")
    return TABLES[number]


def _cell_coordinates(row: Axis, column: Axis) -> tuple:
    run_spec = row.run or column.run
    group = column.group or row.group
    joint = row.joint or column.joint
    metrics = column.metrics or row.metrics
    return run_spec, group, joint, metrics


def metric_value(metrics_json: dict, group: str | None, joint: str | None, metric: str,
                 joints: list[str]) -> float:
    """One number of metrics.json in the paper's units (percent for precision / recall / F1).

    ``joint == MEAN`` averages ``joints`` (NaN if any is NaN); "map_mse" ignores group and
    joint. KeyError naming what is missing when metrics.json lacks the entry.
    """
    if metric == "map_mse":
        return float(metrics_json["map_mse"])
    if joint == MEAN:
        values = [metric_value(metrics_json, group, j, metric, joints) for j in joints]
        return float(sum(values) / len(values)) if values else math.nan
    groups = metrics_json.get("groups", {})
    if group not in groups or joint not in groups[group]:
        raise KeyError(f"metrics.json has no entry for group {group!r}, joint {joint!r} "
                       f"(groups: {sorted(groups)})")
    value = groups[group][joint][metric]
    value = math.nan if value is None else float(value)
    return 100.0 * value if metric in PERCENT_METRICS else value


def _precisions(specs: list[RunSpec], default: str) -> str:
    """The precision the runs ``specs`` train in: ``default`` (the profile's, resolved for this
    machine), and the runs that set their own, e.g. "mixed_bfloat16; VAT (eps1, eps0.1) in
    float32"."""
    own: dict[str, list[str]] = {}
    for spec in specs:
        precision = dict(spec.settings).get("loop.precision", default)
        if precision != default:
            own.setdefault(precision, []).append(spec.name)
    return "; ".join([default] + [f"{', '.join(names)} in {precision}"
                                  for precision, names in sorted(own.items())])


class TableBuilder:
    """Computes TableResults of TableDefs with one Runner (runs are shared through its cache)."""

    def __init__(self, runner: Runner):
        self.runner = runner

    def build(self, table: TableDef) -> TableResult:
        """Trains / evaluates what the table needs (cached) and lays out its panels."""
        self.runner.data.check({s.dataset for s in table.runs()})
        since = {key: len(records) for key, records in self.runner.steps.items()}
        paper = table.paper
        joints = table.joints()
        metrics_by_run: dict[tuple, dict] = {}
        panels = []
        for rule, parse in table.evaluations():
            evaluation = EvalSpec(rule, table.eval_flags, parse)
            ours, published = {}, {}
            columns = []
            for j, col in enumerate(table.columns):
                columns.append(Column(col.title, col.metrics or table.rows[0].metrics,
                                      col.published_only))
                for i, row in enumerate(table.rows):
                    run_spec, group, joint, metrics = _cell_coordinates(row, col)
                    paper_row = row.paper_row or row.title
                    published[(i, j)] = tuple(
                        None if col.ours_only else
                        paper.value(paper_row, col.paper_column + row.paper_column + (m,))
                        for m in metrics)
                    if col.published_only:
                        continue
                    key = (run_spec, evaluation)
                    if key not in metrics_by_run:
                        metrics_by_run[key] = self.runner.evaluate(run_spec, evaluation)
                    ours[(i, j)] = tuple(metric_value(metrics_by_run[key], group, joint, m,
                                                      joints) for m in metrics)
            panels.append(Panel(table.panel_title(rule, parse), table.row_header,
                                tuple(r.title for r in table.rows), tuple(columns), ours,
                                published))
        records = self._run_records(table, metrics_by_run, since)
        return TableResult(table.number, table.title, self._header(table, records),
                           panels,
                           [*table.notes, *table.parse_notes(), *table.eval_flag_notes],
                           records)

    def _header(self, table: TableDef, records: list[dict]) -> list[str]:
        data = self.runner.data
        profile = data.profile
        lines = []
        for dataset, scale in sorted({(s.dataset, s.scale) for s in table.runs()}):
            dp = profile.dataset(dataset, scale)
            specs = [s for s in table.runs() if (s.dataset, s.scale) == (dataset, scale)]
            sizes = ", ".join(f"{m} trained as {dp.model_name(m)}"
                              for m in sorted({s.model for s in specs}))
            crops = any(s.crops for s in specs)
            size = (f"{dp.crop_size}x{dp.crop_size} crops" if crops
                    else f"{dp.input_size[0]}x{dp.input_size[1]} inputs")
            lines.append(f"Profile {profile.name}, {dataset}: {sizes}; {size}; "
                         f"{dp.iterations} iterations of batch {dp.batch_size}; "
                         f"{_precisions(specs, dp.resolved_precision)}.")
            main = profile.dataset(dataset, MAIN)
            if dp != main:
                lines.append(
                    f"Sweep scale: this table's {len(specs)} models are trained smaller than "
                    f"the {dataset} models of the other tables ({main.input_size[0]}x"
                    f"{main.input_size[1]} inputs, {main.iterations} iterations), as it trains "
                    "many; compare its rows with each other, not with those tables.")
            lines.append(f"Data ({dataset}): {data.description(dataset)}.")
        if any(data.is_synthetic(d) for d in {s.dataset for s in table.runs()}):
            lines.append("SYNTHETIC data: our numbers are not comparable with the paper's.")
        lines.append(FINAL_CHECKPOINT)
        commit = git_commit()
        lines.append(f"Code: commit {commit}.")
        others = collections.Counter(
            step["git_commit"] for record in records
            for step in record["steps"] + record["teacher_steps"]
            if step["git_commit"] != commit)
        if others:
            listed = ", ".join(f"{c} ({n} step{'s' if n > 1 else ''})"
                               for c, n in sorted(others.items()))
            lines.append(f"Reused from the cache, some steps ran with other code: {listed}; "
                         "--force runs them again with this code.")
        return lines

    def _steps(self, key: str, since: dict[str, int]) -> list[dict]:
        """The first record of each step of run ``key`` made while this table was built
        (``since``: the runner's record counts before): a run this table trained, then reused
        for its second metric rule, is reported as trained; one an earlier table trained, as
        reused."""
        first: dict[str, StepRecord] = {}
        for record in self.runner.steps.get(key, [])[since.get(key, 0):]:
            first.setdefault(record.step, record)
        return [dataclasses.asdict(s) for s in first.values()]

    def _run_records(self, table: TableDef, metrics_by_run: dict,
                     since: dict[str, int]) -> list[dict]:
        """Per run: what it is, its settings, the records of its steps (and its teacher's), and
        ``git_commit``, the commit of the code that trained it (``StepRecord.git_commit``)."""
        records = []
        for spec in table.runs():
            resolved = self.runner.resolve(spec)
            evaluations = {e.folder: m for (s, e), m in metrics_by_run.items() if s == spec}
            steps = self._steps(resolved.key, since)
            trained = [s["git_commit"] for s in steps if s["step"] == "training"]
            teacher_steps = self._steps(resolved.teacher.key, since) if resolved.teacher else []
            records.append({
                "key": resolved.key, "directory": resolved.directory,
                "name": spec.name, "dataset": spec.dataset, "method": spec.method,
                "model": spec.model, "trained_as": resolved.model_name,
                "flags": spec.train_flags, "crops": spec.crops,
                "teacher": resolved.teacher.key if resolved.teacher else None,
                "settings": resolved.settings, "train_flags": resolved.train_flags,
                "git_commit": trained[0] if trained else "unknown", "steps": steps,
                "teacher_steps": teacher_steps,
                "wall_time_s": sum(s["wall_time_s"] for s in steps),
                "metrics": evaluations,
            })
        return records
