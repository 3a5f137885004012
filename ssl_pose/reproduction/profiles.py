"""Profiles of the paper-table runs: how big every run is, per dataset, in one small table.

``paper``
    The paper's settings (section "Training Details", docs/method.md sections 3 and 6): inputs
    256 x 320 (EndoVis) and 288 x 384 (RMIT), 128 x 128 RMIT bounding-box crops (Table 2),
    DAU-Net-64-3 or DAU-Net-32-3 as each table says, 50,000 iterations of batch 5, float32,
    the methods' own checkpoint interval (200, VAT 250). Runs on the real data only.
``quick`` (the default)
    The synthetic stand-in at reduced scale, sized for a 2-core CPU: EndoVis 128 x 160 and
    RMIT 96 x 128 inputs, DAU-Net-16-4 in place of DAU-Net-64-3 (DAU-Net-8-4 for DAU-Net-32-3),
    a few thousand iterations with a cosine learning-rate decay and weight averaging, and the
    precision this machine runs fastest ("auto": bfloat16 mixed precision on a CPU with native
    bfloat16, float32 on one without, where bfloat16 is emulated and slower; RMIT: 10% dropout
    for such short runs). Its numbers show the pipeline learns; they are not the paper's
    experiment.

    The quick profile has a second, smaller **sweep scale** for the EndoVis tables that train
    many models (Tables 4, 7, 8: five, six and four models, three of them VAT, whose step
    costs several supervised steps): 96 x 120 inputs and 2,000 iterations, the smallest scale
    measured at which the sweep baseline finds the claspers (README, "Quick-profile results",
    has the scales tried and the tables' times). Its models are compared with each other within
    their tables; they are not the models of Tables 5, 6, 9, 11, 12. The paper and smoke
    profiles have no separate sweep scale: a sweep run there is the main run with the same
    settings, and shares its cached model. ``Profile.without_sweep``
    (``experiments.tables --nosweep_scale``) does the same for the quick profile, for a machine
    with time to spare.
``smoke``
    Tiny settings (32 x 40 inputs, DAU-Net-4-3, 3 iterations) on the smoke stand-in, so that
    tests can run every table's whole path (train -> evaluate -> render).

A table names its model by the paper's name ("DAU-Net-64-3"); ``DatasetProfile.base_features``
maps that name to the width actually trained at this profile. Everything here is a training
setting: ``DatasetProfile.overrides`` are typed ``(settings path, value)`` pairs, checked against
the TrainSettings fields when the profile is defined, and ``DatasetProfile.train_flags`` their
train-command flags (``ssl_pose.training.settings_flags``), what every run of the dataset passes
to ``python -m experiments.train`` before the run's own.
"""
from __future__ import annotations

import dataclasses

from ssl_pose import config
from ssl_pose.hardware import AUTO, resolve_precision
from ssl_pose.training import settings_flags

PAPER, QUICK, SMOKE = "paper", "quick", "smoke"
MAIN, SWEEP = "main", "sweep"
SCALES = (MAIN, SWEEP)
PROFILES = (QUICK, SMOKE, PAPER)
DEFAULT_PROFILE = QUICK
MODELS = ("DAU-Net-64-3", "DAU-Net-32-3")


@dataclasses.dataclass(frozen=True)
class DatasetProfile:
    """Run sizes of one dataset at one profile.

    Attributes:
      input_size: network input (height, width), pixels.
      crop_size: side of the square RMIT bounding-box crops of Table 2, pixels (None: EndoVis).
      base_features: paper model name -> base feature count trained at this profile.
      depth: DAU-Net depth (resolution levels).
      iterations, batch_size: optimizer steps and samples per step.
      precision: Keras dtype policy ("float32", "mixed_bfloat16", "mixed_float16"), or "auto"
        for the one this machine runs fastest (``ssl_pose.hardware``), resolved by
        ``train_flags`` so that a run's flags and cache key name the policy it trained with.
      checkpoint_every: checkpoint interval; None leaves the train command's default.
      extra: further settings of every run at this profile, ``(settings path, value)`` pairs
        (``settings_flags``), e.g. the learning-rate schedule and weight averaging that short
        CPU runs need (the paper uses neither); checked when the profile is defined.
    """

    input_size: tuple[int, int]
    crop_size: int | None
    base_features: dict[str, int]
    depth: int
    iterations: int
    batch_size: int
    precision: str
    checkpoint_every: int | None = None
    extra: tuple[tuple[str, object], ...] = ()

    def __post_init__(self):
        """Checks every setting against its field (precision "auto" unresolved)."""
        for model in self.base_features:
            for crops in (False, True) if self.crop_size else (False,):
                settings_flags.check_overrides(self._pairs(model, crops, self.precision))

    def model_name(self, model: str) -> str:
        """The name of what ``model`` becomes at this profile, e.g. "DAU-Net-16-4"."""
        return f"DAU-Net-{self.features(model)}-{self.depth}"

    def features(self, model: str) -> int:
        """Base features of the paper model ``model``; ValueError naming the known models."""
        if model not in self.base_features:
            raise ValueError(
                f"unknown model {model!r}; expected one of {tuple(self.base_features)}")
        return self.base_features[model]

    @property
    def resolved_precision(self) -> str:
        """``precision`` with "auto" resolved for this machine."""
        return resolve_precision(self.precision)

    def overrides(self, model: str, crops: bool = False) -> tuple[tuple[str, object], ...]:
        """Settings ``(path, value)`` of a run of ``model`` at this profile (``crops``: Table 2),
        the precision resolved for this machine."""
        return self._pairs(model, crops, self.resolved_precision)

    def _pairs(self, model: str, crops: bool, precision: str) -> tuple[tuple[str, object], ...]:
        size = (self.crop_size, self.crop_size) if crops else self.input_size
        pairs = [("model.base_features", self.features(model)), ("model.depth", self.depth),
                 ("data.input_size", size), ("loop.iterations", self.iterations),
                 ("loop.batch_size", self.batch_size), ("loop.precision", precision)]
        if self.checkpoint_every is not None:
            pairs.append(("loop.checkpoint_every", self.checkpoint_every))
        return tuple(pairs) + self.extra

    def train_flags(self, model: str, crops: bool = False) -> dict[str, object]:
        """Train-command flags of :meth:`overrides`."""
        return settings_flags.to_flags(self.overrides(model, crops))


@dataclasses.dataclass(frozen=True)
class Profile:
    """A named set of run sizes.

    Attributes:
      name: "paper", "quick" or "smoke".
      real_data: True when the runs need the real datasets (--data_root); False when they use
        the synthetic stand-in of ``synthetic_profile``.
      synthetic_profile: profile of the synthetic stand-in (ssl_pose.data.synthetic).
      datasets: dataset name -> DatasetProfile of the main scale.
      sweep_datasets: dataset name -> DatasetProfile of the sweep scale, where it differs from
        the main one.
    """

    name: str
    real_data: bool
    synthetic_profile: str | None
    datasets: dict[str, DatasetProfile]
    sweep_datasets: dict[str, DatasetProfile] = dataclasses.field(default_factory=dict)

    def dataset(self, name: str, scale: str = MAIN) -> DatasetProfile:
        """Run sizes of dataset ``name`` at ``scale`` ("main" or "sweep"; a dataset without a
        sweep entry uses its main sizes); ValueError naming an unknown dataset or scale."""
        config.get_spec(name)
        if scale not in SCALES:
            raise ValueError(f"unknown scale {scale!r}; expected one of {SCALES}")
        if scale == SWEEP and name in self.sweep_datasets:
            return self.sweep_datasets[name]
        return self.datasets[name]

    def without_sweep(self) -> "Profile":
        """This profile with the sweep scale equal to the main one (``--nosweep_scale``)."""
        return dataclasses.replace(self, sweep_datasets={})


_PAPER_FEATURES = {"DAU-Net-64-3": 64, "DAU-Net-32-3": 32}
_QUICK_SCHEDULE = (("optimizer.schedule", "cosine"), ("optimizer.final_fraction", 0.05),
                   ("optimizer.weight_average_decay", 0.99))
# Deterministic TF ops, so that `make tableN` gives the README's numbers again on the same kind
# of machine (their cost: README, "Quick-profile results").
_REPRODUCIBLE = (("loop.deterministic", True),)

# The values the lead tunes live here, one row per dataset and profile.
_TABLE = {
    PAPER: {
        config.ENDOVIS: DatasetProfile((256, 320), None, _PAPER_FEATURES, 3, 50_000, 5, "float32"),
        config.RMIT: DatasetProfile((288, 384), 128, _PAPER_FEATURES, 3, 50_000, 5, "float32"),
    },
    QUICK: {
        # DAU-Net-16-4 for DAU-Net-64-3: a quarter of the width, one more resolution level so
        # the reduced-resolution network still sees enough context for the End joint (at depth
        # 3 it never found it: README, "Quick-profile results"); short runs decay the learning
        # rate. The weight average goes to the run's averaged/; the tables report the final
        # training checkpoint (README, "Training").
        config.ENDOVIS: DatasetProfile((128, 160), None, {"DAU-Net-64-3": 16, "DAU-Net-32-3": 8},
                                       4, 3000, 5, AUTO, 500, _QUICK_SCHEDULE + _REPRODUCIBLE),
        config.RMIT: DatasetProfile((96, 128), 64, {"DAU-Net-64-3": 16, "DAU-Net-32-3": 8},
                                    4, 2500, 5, AUTO, 500,
                                    _QUICK_SCHEDULE + _REPRODUCIBLE + (("model.dropout", 0.1),)),
    },
    SMOKE: {
        config.ENDOVIS: DatasetProfile((32, 40), None, {"DAU-Net-64-3": 4, "DAU-Net-32-3": 4},
                                       3, 3, 5, "float32", 3),
        config.RMIT: DatasetProfile((24, 32), 32, {"DAU-Net-64-3": 4, "DAU-Net-32-3": 4},
                                    3, 3, 5, "float32", 3),
    },
}

# The quick profile's sweep scale (module docstring): the main quick EndoVis run at 56% of its
# pixels and two thirds of its iterations. At 64 x 80 and 1,000 iterations the sweep models found
# no clasper (README, "Quick-profile results", has the scales tried and what each reached).
_QUICK_SWEEP = {
    config.ENDOVIS: dataclasses.replace(_TABLE[QUICK][config.ENDOVIS], input_size=(96, 120),
                                        iterations=2000),
}

PROFILE_TABLE: dict[str, Profile] = {
    PAPER: Profile(PAPER, True, None, _TABLE[PAPER]),
    QUICK: Profile(QUICK, False, "quick", _TABLE[QUICK], _QUICK_SWEEP),
    SMOKE: Profile(SMOKE, False, "smoke", _TABLE[SMOKE]),
}


def get_profile(name: str) -> Profile:
    """The Profile called ``name``; ValueError listing the profiles otherwise."""
    try:
        return PROFILE_TABLE[name]
    except KeyError:
        raise ValueError(f"unknown profile {name!r}; expected one of {PROFILES} "
                         "(README.md, 'Paper tables')") from None
