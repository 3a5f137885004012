"""Training hyperparameters: small frozen dataclasses holding the paper's defaults.

Values follow docs/method.md section 6 and the paper's "Learning" / "Regularization" paragraphs:
Adam with default parameters, learning rate 1e-3 held constant, 50,000 iterations, batch 5
(``int(0.8 * 5) = 4`` labelled + 1 unlabelled sample when a method uses unlabelled data),
checkpoints every 200 iterations (250 for VAT), label noise U(-0.01, 0.01), dropout 10%
(EndoVis) / 30% (RMIT). Fields whose paper value depends on the dataset are ``None`` here and
filled in by :func:`resolve`, so a run directory's ``settings.json`` always records concrete
values.
"""
from __future__ import annotations

import dataclasses
from typing import Any

from ssl_pose import config
from ssl_pose.hardware import AUTO, resolve_precision
from ssl_pose.data.records import check_validation_fraction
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
CROP_INPUT_SIZE = config.CROP_INPUT_SIZE


@dataclasses.dataclass(frozen=True)
class ModelSettings:
    """DAU-Net architecture (docs/method.md section 3); the paper's final model is DAU-Net-64-3.

    ``dropout=None`` means the paper's rate for the dataset (``DatasetSpec.dropout``).
    """

    base_features: int = 64
    depth: int = 3
    dropout: float | None = None
    attention: bool = True
    activation: str = "rlrelu"
    dilation: int = 1
    l2: float = 0.0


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
    """

    learning_rate: float = 1e-3
    beta_1: float = 0.9
    beta_2: float = 0.999
    epsilon: float = 1e-8
    schedule: str = "constant"
    decay_steps: int | None = None
    decay_rate: float = 0.1
    final_fraction: float = 0.0
    warmup_steps: int = 0
    weight_average_decay: float | None = None


@dataclasses.dataclass(frozen=True)
class MeanTeacherSettings:
    """Mean teacher (Tarvainen & Valpola 2017) as the paper uses it.

    Teacher = EMA of all student weights with ``ema_decay`` (paper alpha = 0.95); consistency
    weight ``consistency * w(t)`` with ``w`` the sigmoid ramp-up over ``rampup_steps``
    (paper xi in {1, 0.1}, T = 20,000).
    """

    ema_decay: float = 0.95
    consistency: float = 1.0
    rampup_steps: int = 20_000


@dataclasses.dataclass(frozen=True)
class VATSettings:
    """Virtual adversarial training (Miyato et al. 2018): ``epsilon`` in {0.1, 1, 10} (paper),
    one power iteration. ``power_method``: "exact" (J^T J u by a jvp and a vjp, all passes of
    a step sharing their dropout masks) or "original" (the finite difference with step ``xi``,
    1e-6 as in the original code, each pass with its own dropout masks); ``xi`` is used by
    "original" only. See ``ssl_pose.training.vat``."""

    epsilon: float = 1.0
    xi: float = 1e-6
    power_iterations: int = 1
    power_method: str = VAT_EXACT


@dataclasses.dataclass(frozen=True)
class PseudoLabelSettings:
    """Pseudo-labelling's data side (the loss is the supervised one over every sample).

    ``folder``: a pseudo-label folder written by ``python -m experiments.pseudo_label``.
    ``zero_unlabelled_targets``: the original code's behaviour (docs/method.md section 6): every
    unlabelled training frame is used, each with zero target maps plus the label noise (as every
    training target), and no folder is needed.
    Its published pseudo-labelling numbers are those of this setting.
    """

    folder: str | None = None
    zero_unlabelled_targets: bool = False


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

    data_root: str | None = None
    input_size: tuple[int, int] | None = None
    augment: str | None = None
    label_noise: float = 0.01
    labelled_fraction: float = 0.8
    joints: tuple[str, ...] | None = None
    rmit_crops: bool = False
    validation_fraction: float = 0.1
    validation_frames: int = 0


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
    """

    iterations: int = 50_000
    batch_size: int = 5
    loss_scale_factor: float = 1.0
    checkpoint_every: int | None = None
    max_checkpoints: int = 3
    eval_every: int = 0
    best_metric: str | None = None
    best_mode: str = "max"
    best_split: str = VALIDATION
    summary_every: int = 100
    image_summary_every: int = 1000
    log_every: int = 100
    seed: int = 0
    deterministic: bool = False
    precision: str = "float32"


@dataclasses.dataclass(frozen=True)
class TrainSettings:
    """Everything one training run needs; :func:`resolve` fills the dataset-dependent fields."""

    dataset: str = config.ENDOVIS
    method: str = SUPERVISED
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
        """Labelled samples per (global) batch: ``int(fraction * batch)``, or all of it."""
        if not self.uses_unlabelled:
            return self.loop.batch_size
        return int(self.data.labelled_fraction * self.loop.batch_size)

    @property
    def holds_out_validation(self) -> bool:
        """Whether training leaves out the validation split: periodic evaluation runs on it.

        Without periodic evaluation (no checkpoint selection) training uses every labelled
        frame.
        """
        return bool(self.loop.eval_every) and self.loop.best_split == VALIDATION

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def resolve(settings: TrainSettings) -> TrainSettings:
    """Fill every None that means "the paper's value for this dataset", then validate.

    Raises ValueError (see :func:`validate`) for an unknown method / dataset or inconsistent
    values.
    """
    if settings.method not in METHODS:
        raise ValueError(f"unknown method {settings.method!r}; expected one of {METHODS}")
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

    Checks the method, dataset, precision, schedule, batch split (``int(fraction * batch) >= 1``
    labelled and ``>= 1`` unlabelled sample when unlabelled data is used), pseudo-labelling's
    data source, the best-checkpoint split and validation fraction (in (0, 1)), and positive
    intervals. See README.md, "Training".
    """
    if settings.method not in METHODS:
        raise ValueError(f"unknown method {settings.method!r}; expected one of {METHODS}")
    config.get_spec(settings.dataset)
    loop, opt = settings.loop, settings.optimizer
    if loop.precision not in PRECISIONS:
        raise ValueError(f"unknown precision {loop.precision!r}; expected one of {PRECISIONS}")
    if opt.schedule not in LR_SCHEDULES:
        raise ValueError(
            f"unknown learning-rate schedule {opt.schedule!r}; expected one of {LR_SCHEDULES}"
        )
    if loop.best_mode not in BEST_MODES:
        raise ValueError(f"best_mode must be one of {BEST_MODES}, got {loop.best_mode!r}")
    if loop.best_split not in BEST_SPLITS:
        raise ValueError(f"best_split must be one of {BEST_SPLITS}, got {loop.best_split!r}")
    check_validation_fraction(settings.data.validation_fraction)
    if loop.batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {loop.batch_size}")
    if settings.uses_unlabelled:
        n_lab = settings.labelled_per_batch
        if n_lab < 1 or loop.batch_size - n_lab < 1:
            raise ValueError(
                f"batch_size {loop.batch_size} is too small for method {settings.method!r}: "
                f"a batch needs int({settings.data.labelled_fraction} * batch) = {n_lab} >= 1 "
                f"labelled and {loop.batch_size - n_lab} >= 1 unlabelled samples "
                "(use batch_size >= 2; the paper uses 5 = 4 + 1)"
            )
    if settings.data.rmit_crops and (settings.dataset != config.RMIT or settings.uses_unlabelled):
        raise ValueError(
            "rmit_crops (Table 2's bounding-box crops) exists for dataset 'rmit' with method "
            f"'supervised' only (crops need labels), got {settings.dataset!r} / "
            f"{settings.method!r}")
    if settings.data.joints:
        config.with_joints(config.get_spec(settings.dataset), settings.data.joints)
    if settings.method == PSEUDO_LABEL:
        pl = settings.pseudo_label
        if not pl.folder and not pl.zero_unlabelled_targets:
            raise ValueError(
                "method 'pseudo_label' needs a pseudo-label folder (written by "
                "`python -m experiments.pseudo_label`), or zero_unlabelled_targets=True for "
                "the original code's behaviour; see README.md, 'Pseudo-labelling'"
            )
    for name in ("iterations", "checkpoint_every", "summary_every", "log_every",
                 "image_summary_every", "max_checkpoints"):
        value = getattr(loop, name)
        if value is not None and value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    if loop.eval_every < 0:
        raise ValueError(f"eval_every must be >= 0 (0 = off), got {loop.eval_every}")
    mt = settings.mean_teacher
    if not 0.0 <= mt.ema_decay < 1.0:
        raise ValueError(f"mean teacher ema_decay must be in [0, 1), got {mt.ema_decay}")
    if opt.weight_average_decay is not None and not 0.0 <= opt.weight_average_decay < 1.0:
        raise ValueError(
            f"weight_average_decay must be in [0, 1) or None, got {opt.weight_average_decay}"
        )
    if settings.vat.power_iterations < 1:
        raise ValueError(f"VAT power_iterations must be >= 1, got {settings.vat.power_iterations}")
    if settings.vat.power_method not in VAT_POWER_METHODS:
        raise ValueError(f"unknown VAT power_method {settings.vat.power_method!r}; expected one "
                         f"of {VAT_POWER_METHODS}")


def from_dict(values: dict[str, Any]) -> TrainSettings:
    """Inverse of ``TrainSettings.to_dict`` (e.g. a run directory's settings.json)."""
    nested = {
        "model": ModelSettings,
        "optimizer": OptimizerSettings,
        "data": DataSettings,
        "loop": LoopSettings,
        "mean_teacher": MeanTeacherSettings,
        "vat": VATSettings,
        "pseudo_label": PseudoLabelSettings,
    }
    kwargs = dict(values)
    for key, cls in nested.items():
        if key in kwargs:
            kwargs[key] = cls(**kwargs[key])
    data = kwargs.get("data")
    if data is not None:
        kwargs["data"] = dataclasses.replace(
            data, input_size=tuple(data.input_size) if data.input_size else None,
            joints=tuple(data.joints) if data.joints else None)
    return TrainSettings(**kwargs)
