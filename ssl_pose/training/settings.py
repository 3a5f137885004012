"""Training hyperparameters: small frozen dataclasses holding the paper's defaults.

Values follow docs/method.md section 6 and the paper's "Learning" / "Regularization" paragraphs:
Adam with default parameters, learning rate 1e-3 held constant, 50,000 iterations, batch 5
(``int(0.8 * 5) = 4`` labelled + 1 unlabelled sample when a method uses unlabelled data),
checkpoints every 200 iterations (250 for VAT), label noise U(-0.01, 0.01), dropout 10%
(EndoVis) / 30% (RMIT). Fields whose paper value depends on the dataset are ``None`` here and
filled in by :func:`resolve`, so a run directory's ``settings.json`` always records concrete
values.

Each leaf field is declared with :func:`setting`: its default (the only place it is written),
the train command's flag name, help text, choices and range. :func:`validate` checks every
field against them; ``ssl_pose.training.settings_flags`` turns them into the train command's
flags and ``--params_override``. A field is named by its path, "section.field" (``vat.epsilon``)
or "field" at the top level (``method``); :func:`leaves` lists them.
"""
from __future__ import annotations

import dataclasses
import functools
import typing
from typing import Any

from ssl_pose import config
from ssl_pose.data.batches import split_batch
from ssl_pose.data.records import check_validation_fraction
from ssl_pose.hardware import AUTO, resolve_precision
# The method names, and those whose batches hold int(labelled_fraction * batch) labelled
# samples + the rest unlabelled or pseudo-labelled, from the registry (which imports nothing).
from ssl_pose.training.methods import (  # noqa: F401 (re-exported: S.MEAN_TEACHER)
    MEAN_TEACHER,
    METHODS,
    PSEUDO_LABEL,
    SEMI_SUPERVISED_METHODS,
    SUPERVISED,
    VAT,
)

VAT_EXACT = "exact"
VAT_ORIGINAL = "original"
VAT_POWER_METHODS = (VAT_EXACT, VAT_ORIGINAL)  # ssl_pose.training.vat's module docstring

PRECISIONS = ("float32", "mixed_bfloat16", "mixed_float16")
LR_SCHEDULES = ("constant", "cosine", "step")
BEST_MODES = ("max", "min")
VALIDATION, TEST = "validation", "test"
BEST_SPLITS = (VALIDATION, TEST)
ACTIVATIONS = ("rlrelu", "lrelu", "relu")  # ssl_pose.model.layers.ACTIVATIONS, in flag order
CROP_INPUT_SIZE = config.CROP_INPUT_SIZE


# The fields a resumed run may change without --allow_changes (``ssl_pose.training.resume``):
# they change neither what the steps done so far mean nor what later steps compute, only what
# is logged and summarised, and when checkpoints are written and how many are kept. Periodic
# evaluation (``loop.eval_every``, ``best_*``) is not among them: it decides which frames are
# held out of training and which checkpoint is the best. ``loop.iterations`` may change freely
# only while the learning-rate schedule does not depend on it
# (``ssl_pose.training.schedules.schedule_uses_iterations``).
FREE_ON_RESUME = ("loop.checkpoint_every", "loop.max_checkpoints", "loop.summary_every",
                  "loop.image_summary_every", "loop.log_every")
ITERATIONS = "loop.iterations"
# The fields no resumption may change, --allow_changes or not: they decide what the run's
# checkpoint holds (the network, the method's own state such as mean teacher's teacher), so a
# checkpoint of the old value cannot be restored into the new run. Two fields do so for some
# changes only (``ssl_pose.training.resume``): ``loop.precision`` to or from mixed_float16
# (its loss scale is optimizer state) and ``optimizer.weight_average_decay`` to or from None
# (the average is checkpoint state).
FIXED_ON_RESUME = ("dataset", "method")
FIXED_SECTIONS_ON_RESUME = ("model",)


def setting(default, flag: str | tuple[str, ...] | None = None, help: str = "", *,
            choices: tuple | None = None, enum_flag: bool = True, minimum: float | None = None,
            above: float | None = None, maximum: float | None = None,
            below: float | None = None, label: str | None = None, path: bool = False,
            recorded: bool = False):
    """A settings field whose metadata says how users set it (``ssl_pose.training.settings_flags``).

    Args:
      default: the field's default, the one source of it (flags and overrides read it here).
      flag: the train command's flag name; a tuple of names for a fixed-length tuple field,
        one flag per element (``data.input_size``: input_height, input_width); None: no flag.
      help: the flag's help text.
      choices: the valid values (checked by :func:`validate`); with ``enum_flag`` the flag is
        an enum of them, else a free string checked later (``method``: its message lists them).
      minimum, above: the valid range's lower bound, inclusive (``minimum <= value``) or
        exclusive (``above < value``); at most one of them, or neither.
      maximum, below: its upper bound, inclusive (``value <= maximum``) or exclusive
        (``value < below``); at most one of them, or neither. A tuple field's every element
        must be in range.
      label: how error messages name the field (default: its name).
      path: a folder path, made absolute when read from a flag or an override.
      recorded: written by the train command itself; no flag and no override sets it.
    """
    if (minimum is not None and above is not None) or (maximum is not None and below is not None):
        raise TypeError("setting() takes one lower bound (minimum or above) and one upper bound "
                        "(maximum or below)")
    metadata = {"flag": flag, "help": help, "choices": choices, "enum_flag": enum_flag,
                "minimum": minimum, "above": above, "maximum": maximum, "below": below,
                "label": label, "path": path, "recorded": recorded}
    return dataclasses.field(default=default, metadata=metadata)


@dataclasses.dataclass(frozen=True)
class ModelSettings:
    """DAU-Net architecture (docs/method.md section 3); the paper's final model is DAU-Net-64-3.

    ``dropout=None`` means the paper's rate for the dataset (``DatasetSpec.dropout``).
    """

    base_features: int = setting(64, "base_features", "DAU-Net base features.", minimum=1)
    depth: int = setting(3, "depth", "DAU-Net resolution levels.", minimum=1)
    dropout: float | None = setting(None, "dropout",
                                    "Dropout rate (default: 0.1 EndoVis, 0.3 RMIT).",
                                    minimum=0.0, below=1.0)
    attention: bool = setting(True, "attention", "Attention gates (False: plain U-Net skips).")
    activation: str = setting("rlrelu", "activation", "Activation.", choices=ACTIVATIONS)
    dilation: int = setting(1, "dilation", "Dilation rate of the main convolutions.", minimum=1)
    l2: float = setting(0.0, "l2", "L2 kernel regularisation weight.", minimum=0.0)


@dataclasses.dataclass(frozen=True)
class OptimizerSettings:
    """Adam and its learning-rate schedule.

    The paper uses Adam "with default parameters" (Kingma & Ba: betas 0.9 / 0.999, epsilon
    1e-8, which is also TF1's default; Keras' own default epsilon is 1e-7) and a constant
    learning rate. ``schedule`` adds optional decay: ``cosine`` decays to
    ``learning_rate * final_fraction`` over ``decay_steps`` (default: all iterations);
    ``step`` multiplies by ``decay_rate`` every ``decay_steps``. ``warmup_steps`` ramps linearly
    from 0. ``weight_average_decay`` (None = off, the paper) keeps an exponential moving average
    of all model weights that evaluation, the best checkpoint and the final export use.
    ``beta_1``, ``beta_2`` and ``epsilon`` have no flag (``--params_override`` sets them).
    """

    learning_rate: float = setting(1e-3, "learning_rate", "Adam learning rate.", above=0.0)
    beta_1: float = setting(0.9, minimum=0.0, below=1.0)
    beta_2: float = setting(0.999, minimum=0.0, below=1.0)
    epsilon: float = setting(1e-8, above=0.0)
    schedule: str = setting("constant", "lr_schedule", "Learning-rate schedule.",
                            choices=LR_SCHEDULES, label="learning-rate schedule")
    decay_steps: int | None = setting(None, "lr_decay_steps",
                                      "Cosine length / step interval of the decay.", minimum=1)
    decay_rate: float = setting(0.1, "lr_decay_rate", "Step decay factor.", above=0.0,
                                maximum=1.0)
    final_fraction: float = setting(0.0, "lr_final_fraction",
                                    "Cosine: final learning rate / initial.", minimum=0.0,
                                    maximum=1.0)
    warmup_steps: int = setting(0, "warmup_steps", "Linear learning-rate warm-up steps.",
                                minimum=0)
    weight_average_decay: float | None = setting(
        None, "weight_average_decay", "EMA decay of an averaged copy of the weights used for "
        "evaluation and written to model_dir/averaged (off by default).", minimum=0.0, below=1.0)


@dataclasses.dataclass(frozen=True)
class MeanTeacherSettings:
    """Mean teacher (Tarvainen & Valpola 2017) as the paper uses it.

    Teacher = EMA of all student weights with ``ema_decay`` (paper alpha = 0.95); consistency
    weight ``consistency * w(t)`` with ``w`` the sigmoid ramp-up over ``rampup_steps``
    (paper xi in {1, 0.1}, T = 20,000).
    """

    ema_decay: float = setting(0.95, "ema_decay", "Mean teacher: EMA decay of the teacher "
                               "weights.", minimum=0.0, below=1.0, label="mean teacher ema_decay")
    consistency: float = setting(1.0, "consistency", "Mean teacher: maximum consistency "
                                 "weight xi.", minimum=0.0, label="mean teacher consistency")
    rampup_steps: int = setting(20_000, "rampup_steps", "Mean teacher: sigmoid ramp-up length "
                                "T.", minimum=0, label="mean teacher rampup_steps")


@dataclasses.dataclass(frozen=True)
class VATSettings:
    """Virtual adversarial training (Miyato et al. 2018): ``epsilon`` in {0.1, 1, 10} (paper),
    one power iteration. ``power_method``: "exact" (J^T J u by a jvp and a vjp, all passes of
    a step sharing their dropout masks) or "original" (the finite difference with step ``xi``,
    1e-6 as in the original code, each pass with its own dropout masks); ``xi`` is used by
    "original" only. See ``ssl_pose.training.vat``."""

    epsilon: float = setting(1.0, "vat_epsilon", "VAT: perturbation norm epsilon.", minimum=0.0,
                             label="VAT epsilon")
    xi: float = setting(1e-6, "vat_xi", "VAT: finite-difference step xi of "
                        "--vat_power_method=original.", above=0.0, label="VAT xi")
    power_iterations: int = setting(1, "vat_power_iterations", "VAT: power iterations.",
                                    minimum=1, label="VAT power_iterations")
    power_method: str = setting(
        VAT_EXACT, "vat_power_method", "VAT: 'exact' (J^T J u by a jvp and a vjp, shared "
        "dropout masks) or 'original' (finite difference with --vat_xi, own masks per pass).",
        choices=VAT_POWER_METHODS, label="VAT power_method")


@dataclasses.dataclass(frozen=True)
class PseudoLabelSettings:
    """Pseudo-labelling's data side (the loss is the supervised one over every sample).

    ``folder``: a pseudo-label folder written by ``python -m experiments.pseudo_label``.
    ``zero_unlabelled_targets``: the original code's behaviour (docs/method.md section 6): every
    unlabelled training frame is used, each with zero target maps plus the label noise (as every
    training target), and no folder is needed.
    Its published pseudo-labelling numbers are those of this setting.
    """

    folder: str | None = setting(None, "pseudo_label_dir", "Pseudo-labelling: folder written by "
                                 "experiments.pseudo_label.", path=True)
    zero_unlabelled_targets: bool = setting(
        False, "zero_unlabelled_targets", "Pseudo-labelling as the original code did: every "
        "unlabelled frame with zero targets plus the label noise, no pseudo-label folder.")


@dataclasses.dataclass(frozen=True)
class DataSettings:
    """What the training input pipeline is asked for.

    ``input_size`` (height, width) and ``augment`` (policy name) default to the dataset's
    paper values when None. ``label_noise``: half-width of the per-sample uniform offset added
    to the training targets (paper 0.01). ``labelled_fraction``: share of each batch that is
    labelled when a method uses unlabelled data (``int(0.8 * batch)``, docs/method.md section 6).
    ``joints``: train on these joints only (None: all of the dataset's), e.g. RMIT's 3-point
    annotation (Tip1, Tip2, Shaft) of Tables 2 and 10; the network outputs their maps (and the
    limbs between them). ``rmit_crops``: train on the supplementary's ground-truth bounding-box
    crops (Table 2; RMIT, supervised only; input 128 x 128 unless given).
    ``validation_fraction``: share of each training sequence's labelled frames held out as the
    validation split (``ssl_pose.data.records.split_validation``) when the run evaluates on it
    (``TrainSettings.holds_out_validation``); ``validation_frames``: how many frames that held
    out, recorded by the train command (0: none held out, training used every labelled frame).
    """

    data_root: str | None = setting(None, "data_root", "Dataset root (data/README.md); default: "
                                    "the synthetic stand-in of --profile.", path=True)
    input_size: tuple[int, int] | None = setting(
        None, ("input_height", "input_width"),
        ("Network input height (default: the dataset's).",
         "Network input width (default: the dataset's)."), minimum=1)
    augment: str | None = setting(None, "augment", "Augmentation policy (ssl_pose.data.augment; "
                                  "default: the dataset's paper policy; 'none' disables).")
    label_noise: float = setting(0.01, "label_noise",
                                 "Half-width of the uniform per-sample label noise.", minimum=0.0)
    labelled_fraction: float = setting(0.8, "labelled_fraction",
                                       "Labelled share of semi-supervised batches.", above=0.0,
                                       below=1.0)
    joints: tuple[str, ...] | None = setting(
        None, "joints", "Train on these joints only, e.g. Tip1,Tip2,Shaft (RMIT's 3-point "
        "annotation, Tables 2 and 10); default: all.")
    rmit_crops: bool = setting(False, "rmit_crops", "RMIT: train on the supplementary's "
                               "ground-truth bounding-box crops (Table 2), 128 x 128 unless "
                               "--input_height/width.")
    validation_fraction: float = setting(
        0.1, "validation_fraction", "Share of each training sequence's labelled frames held out "
        "as the validation split (a contiguous block at its start; ceil(fraction * n) frames) "
        "when --eval_every evaluates on it.")
    validation_frames: int = setting(0, minimum=0, recorded=True)


@dataclasses.dataclass(frozen=True)
class LoopSettings:
    """Intervals and bookkeeping of the training loop (steps are optimizer steps).

    ``checkpoint_every=None`` means the original's interval: 200, or 250 for VAT.
    ``eval_every=0`` disables periodic evaluation; ``best_metric`` names the key of the
    evaluation dict whose best value (``best_mode`` max/min) is kept under ``model_dir/best``.
    ``best_split``: the split that periodic evaluation, and so the best checkpoint, uses:
    "validation" (default; held out of the training frames, ``DataSettings``) or "test", the
    original code's practice (the paper chose the checkpoints of Tables 4 and 7 by test-set
    loss; results selected that way must be labelled as such).
    ``loss_scale_factor`` multiplies the supervised loss: 1.0 follows the paper; the original
    code's extra ``batch / n_labelled`` factor (1.25 for batch 5) is reached with 1.25.
    ``precision``: a Keras dtype policy of ``PRECISIONS``, or "auto", which :func:`resolve`
    replaces by the one this machine runs fastest (``ssl_pose.hardware.resolve_precision``).
    ``seed`` is in [0, 2**32), the range of NumPy's seed (the loop seeds NumPy with it).
    """

    iterations: int = setting(50_000, "iterations", "Optimizer steps.", minimum=1)
    batch_size: int = setting(5, "batch_size", "Global batch size.", minimum=1)
    loss_scale_factor: float = setting(1.0, "loss_scale_factor", "Factor on the supervised loss "
                                       "(the original's batch / n_labelled is 1.25 for batch 5).",
                                       above=0.0)
    checkpoint_every: int | None = setting(None, "checkpoint_every", "Checkpoint interval "
                                           "(default 200, VAT 250).", minimum=1)
    max_checkpoints: int = setting(3, "max_checkpoints", "Recent checkpoints kept.", minimum=1)
    eval_every: int = setting(0, "eval_every", "Evaluate --best_split every N steps (0: never; "
                              "then training uses every labelled frame).", minimum=0)
    best_metric: str | None = setting(None, "best_metric", "Evaluation key selecting "
                                      "model_dir/best, e.g. map_mse or seen/f1 (see the "
                                      "evaluation log lines).")
    best_mode: str = setting("max", "best_mode", "Whether larger --best_metric is better.",
                             choices=BEST_MODES)
    best_split: str = setting(
        VALIDATION, "best_split", "Split of --eval_every / --best_metric: validation (held out "
        "of the training frames) or test (selection by test-set results, the original's "
        "practice; label results made so).", choices=BEST_SPLITS)
    summary_every: int = setting(100, "summary_every", "Scalar summary interval.", minimum=1)
    image_summary_every: int = setting(1000, "image_summary_every", "Image summary interval.",
                                       minimum=1)
    log_every: int = setting(100, "log_every", "Console line interval when stdout is not a "
                             "terminal.", minimum=1)
    seed: int = setting(0, "seed", "Seed of initialisation, input pipeline and training noise.",
                        minimum=0, below=2**32)
    deterministic: bool = setting(False, "deterministic",
                                  "Deterministic TF ops (reproducible, slower).")
    precision: str = setting(
        "float32", "precision", "Keras dtype policy; mixed_float16 adds loss scaling; auto: "
        "mixed_float16 on a GPU, mixed_bfloat16 on a CPU with native bfloat16 (AMX / "
        "AVX512-BF16), else float32.", choices=(*PRECISIONS, AUTO))


@dataclasses.dataclass(frozen=True)
class TrainSettings:
    """Everything one training run needs; :func:`resolve` fills the dataset-dependent fields."""

    dataset: str = setting(config.ENDOVIS, "dataset", "Dataset to train on.",
                           choices=config.DATASETS)
    method: str = setting(SUPERVISED, "method", f"One of {', '.join(METHODS)}.",
                          choices=METHODS, enum_flag=False)
    model: ModelSettings = ModelSettings()
    optimizer: OptimizerSettings = OptimizerSettings()
    data: DataSettings = DataSettings()
    loop: LoopSettings = LoopSettings()
    mean_teacher: MeanTeacherSettings = MeanTeacherSettings()
    vat: VATSettings = VATSettings()
    pseudo_label: PseudoLabelSettings = PseudoLabelSettings()

    @property
    def spec(self) -> config.DatasetSpec:
        """The dataset's spec, restricted to ``data.joints`` when given."""
        spec = config.get_spec(self.dataset)
        return config.with_joints(spec, self.data.joints) if self.data.joints else spec

    @property
    def uses_unlabelled(self) -> bool:
        """Whether batches mix labelled with unlabelled / pseudo-labelled samples."""
        return self.method in SEMI_SUPERVISED_METHODS

    @property
    def labelled_per_batch(self) -> int:
        """Labelled samples per (global) batch: ``int(fraction * batch)``, or all of it;
        ValueError (``split_batch``) when a mixed batch cannot be split."""
        if not self.uses_unlabelled:
            return self.loop.batch_size
        return split_batch(self.loop.batch_size, self.data.labelled_fraction)[0]

    @property
    def holds_out_validation(self) -> bool:
        """Whether training leaves out the validation split: periodic evaluation runs on it.

        Without periodic evaluation (no checkpoint selection) training uses every labelled
        frame.
        """
        return bool(self.loop.eval_every) and self.loop.best_split == VALIDATION

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class Leaf:
    """One leaf field of TrainSettings: ``path`` "section.name" (or "name" at the top level),
    ``section`` ("" at the top level), the dataclass field, its type hint, and its metadata
    (:func:`setting`)."""

    path: str
    section: str
    field: dataclasses.Field
    hint: Any

    @property
    def name(self) -> str:
        return self.field.name

    @property
    def meta(self):
        return self.field.metadata

    @property
    def flags(self) -> tuple[str, ...]:
        """The field's train flag names (none, one, or one per element)."""
        flag = self.meta.get("flag")
        return () if flag is None else (flag,) if isinstance(flag, str) else tuple(flag)

    @property
    def label(self) -> str:
        return self.meta.get("label") or self.name


def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


SECTIONS: dict[str, type] = {name: hint for name, hint in _hints(TrainSettings).items()
                             if dataclasses.is_dataclass(hint)}


@functools.cache  # the settings classes are fixed at import; resolving type hints is slow
def leaves() -> tuple[Leaf, ...]:
    """Every leaf field, the top-level ones first, then each section's in declaration order."""
    out = [Leaf(f.name, "", f, _hints(TrainSettings)[f.name])
           for f in dataclasses.fields(TrainSettings) if f.name not in SECTIONS]
    for section, cls in SECTIONS.items():
        hints = _hints(cls)
        out += [Leaf(f"{section}.{f.name}", section, f, hints[f.name])
                for f in dataclasses.fields(cls)]
    return tuple(out)


def leaf_value(settings: TrainSettings, leaf: Leaf):
    """The value of ``leaf`` in ``settings``."""
    holder = getattr(settings, leaf.section) if leaf.section else settings
    return getattr(holder, leaf.name)


def value_type(hint) -> tuple[Any, bool]:
    """``(base type, optional)`` of a field's hint: ``int | None`` -> ``(int, True)``; tuple
    hints stay as ``tuple[int, int]`` / ``tuple[str, ...]``."""
    args = typing.get_args(hint)
    if type(None) in args:
        (base,) = [a for a in args if a is not type(None)]
        return base, True
    return hint, False


def _type_error(leaf: Leaf, value) -> str | None:
    """What is wrong with the type of ``value`` for ``leaf`` (None: nothing)."""
    base, optional = value_type(leaf.hint)
    if value is None:
        return None if optional else "expected a value, not None"
    if typing.get_origin(base) is tuple:
        args = typing.get_args(base)
        item = args[0]
        if not isinstance(value, (tuple, list)) or (args[-1] is not Ellipsis
                                                   and len(value) != len(args)):
            size = "any number of" if args[-1] is Ellipsis else f"{len(args)}"
            return f"expected a sequence of {size} {item.__name__} values"
        bad = [v for v in value if _type_error_of(item, v)]
        return f"expected {item.__name__} values, got {bad}" if bad else None
    return _type_error_of(base, value)


def _type_error_of(base: type, value) -> str | None:
    if base is bool:
        ok = isinstance(value, bool)
    elif base is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif base is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    else:
        ok = isinstance(value, base)
    return None if ok else f"expected {base.__name__}, got {type(value).__name__} {value!r}"


def check_field(leaf: Leaf, value) -> None:
    """ValueError naming the field (its path and flag) when ``value`` has the wrong type, is not
    one of its choices, or is outside its range; None passes the choice and range checks."""
    names = ", ".join([leaf.path] + [f"--{flag}" for flag in leaf.flags])
    problem = _type_error(leaf, value)
    if problem:
        raise ValueError(f"{names}: {problem}")
    if value is None:
        return
    choices = leaf.meta.get("choices")
    if choices is not None and value not in choices:
        raise ValueError(f"unknown {leaf.label} {value!r} ({names}); expected one of {choices}")
    items = value if isinstance(value, (tuple, list)) else (value,)
    if not all(_in_range(leaf.meta, item) for item in items):
        raise ValueError(f"{leaf.label} must be {_range_text(leaf.meta)} ({names}), got {value}")


def _in_range(meta, number) -> bool:
    """Whether ``number`` is within the bounds of a field's metadata (:func:`setting`)."""
    minimum, above, maximum, below = (meta.get(k) for k in ("minimum", "above", "maximum", "below"))
    return ((minimum is None or number >= minimum) and (above is None or number > above)
            and (maximum is None or number <= maximum) and (below is None or number < below))


def _range_text(meta) -> str:
    """A field's valid range as error messages state it: "in [0, 1)", ">= 1", "> 0"..."""
    def text(bound):
        return f"{bound:g}" if isinstance(bound, float) else str(bound)

    low = (f"[{text(meta['minimum'])}" if meta.get("minimum") is not None
           else f"({text(meta['above'])}" if meta.get("above") is not None else None)
    high = (f"{text(meta['maximum'])}]" if meta.get("maximum") is not None
            else f"{text(meta['below'])})" if meta.get("below") is not None else None)
    if low and high:
        return f"in {low}, {high}"
    if low:
        return (">= " if low[0] == "[" else "> ") + low[1:]
    return ("<= " if high[-1] == "]" else "< ") + high[:-1]


def resolve(settings: TrainSettings) -> TrainSettings:
    """Fill every None that means "the paper's value for this dataset", then validate.

    Raises ValueError (see :func:`validate`) for an unknown method / dataset or inconsistent
    values.
    """
    check_field(_LEAVES["method"], settings.method)
    spec = config.get_spec(settings.dataset)
    model = settings.model
    if model.dropout is None:
        model = dataclasses.replace(model, dropout=spec.dropout)
    data = settings.data
    default_size = CROP_INPUT_SIZE if data.rmit_crops else spec.input_size
    data = dataclasses.replace(
        data,
        input_size=tuple(data.input_size or default_size),
        augment=data.augment or spec.augment_policy,
        joints=tuple(data.joints) if data.joints else None,
    )
    loop = dataclasses.replace(settings.loop, precision=resolve_precision(settings.loop.precision))
    if loop.checkpoint_every is None:
        loop = dataclasses.replace(
            loop, checkpoint_every=250 if settings.method == VAT else 200
        )
    resolved = dataclasses.replace(settings, model=model, data=data, loop=loop)
    validate(resolved)
    return resolved


def validate(settings: TrainSettings) -> None:
    """Raise ValueError naming the offending value when ``settings`` cannot train.

    Checks every field against its type, choices and range (:func:`setting`, :func:`check_field`:
    method, dataset, precision, schedule, intervals, decays...), the batch split
    (:func:`ssl_pose.data.batches.split_batch`) when unlabelled data is used, the validation
    fraction (in (0, 1)), Table 2's crops, the joints, and pseudo-labelling's data source.
    See README.md, "Training".
    """
    for leaf in _LEAVES.values():
        check_field(leaf, leaf_value(settings, leaf))
    check_validation_fraction(settings.data.validation_fraction)
    if settings.uses_unlabelled:
        split_batch(settings.loop.batch_size, settings.data.labelled_fraction)
    if settings.data.rmit_crops and (settings.dataset != config.RMIT or settings.uses_unlabelled):
        raise ValueError(
            "rmit_crops (Table 2's bounding-box crops) exists for dataset 'rmit' with method "
            f"'supervised' only (crops need labels), got {settings.dataset!r} / "
            f"{settings.method!r}")
    if settings.data.joints:
        config.with_joints(config.get_spec(settings.dataset), settings.data.joints)
    pl = settings.pseudo_label
    if settings.method != PSEUDO_LABEL and (pl.folder or pl.zero_unlabelled_targets):
        given = "pseudo_label_dir" if pl.folder else "zero_unlabelled_targets"
        raise ValueError(
            f"{given} is a setting of method 'pseudo_label'; method {settings.method!r} does "
            "not read pseudo labels (see README.md, 'Pseudo-labelling')")
    if settings.method == PSEUDO_LABEL:
        if pl.folder and pl.zero_unlabelled_targets:
            raise ValueError(
                f"pseudo_label_dir={pl.folder!r} and zero_unlabelled_targets=True: the second "
                "trains on zero targets instead of the folder's pseudo labels; give one of them "
                "(see README.md, 'Pseudo-labelling')")
        if not pl.folder and not pl.zero_unlabelled_targets:
            raise ValueError(
                "method 'pseudo_label' needs a pseudo-label folder (written by "
                "`python -m experiments.pseudo_label`), or zero_unlabelled_targets=True for "
                "the original code's behaviour; see README.md, 'Pseudo-labelling'"
            )


def from_dict(values: dict[str, Any]) -> TrainSettings:
    """Inverse of ``TrainSettings.to_dict`` (e.g. a run directory's settings.json)."""
    kwargs = dict(values)
    for key, cls in SECTIONS.items():
        if key in kwargs:
            kwargs[key] = cls(**kwargs[key])
    data = kwargs.get("data")
    if data is not None:
        kwargs["data"] = dataclasses.replace(
            data, input_size=tuple(data.input_size) if data.input_size else None,
            joints=tuple(data.joints) if data.joints else None)
    return TrainSettings(**kwargs)


_LEAVES: dict[str, Leaf] = {leaf.path: leaf for leaf in leaves()}
