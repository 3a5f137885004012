"""Training settings: the fields' flags, --params_override, validation, settings.json, and the
typed settings of the table runs and profiles."""
import json
import os

import pytest
from absl import flags

from experiments import train as train_command
from ssl_pose.data import pipeline
from ssl_pose.data.batches import split_batch
from ssl_pose.reproduction import profiles, runs
from ssl_pose.training import settings as S
from ssl_pose.training import settings_flags

# The train command's flags as they were before the settings fields carried them:
# (name, absl flag type, default[, enum values]). Users' scripts and flagfiles use these.
TRAIN_FLAGS = [
    ('activation', 'string enum', 'rlrelu', ('rlrelu', 'lrelu', 'relu')),
    ('attention', 'bool', True),
    ('augment', 'string', None),
    ('base_features', 'int', 64),
    ('batch_size', 'int', 5),
    ('best_metric', 'string', None),
    ('best_mode', 'string enum', 'max', ('max', 'min')),
    ('best_split', 'string enum', 'validation', ('validation', 'test')),
    ('checkpoint_every', 'int', None),
    ('consistency', 'float', 1.0),
    ('data_root', 'string', None),
    ('dataset', 'string enum', 'endovis', ('endovis', 'rmit')),
    ('depth', 'int', 3),
    ('deterministic', 'bool', False),
    ('dilation', 'int', 1),
    ('distribute', 'string enum', 'none', ('none', 'mirrored', 'multi_worker')),
    ('dropout', 'float', None),
    ('ema_decay', 'float', 0.95),
    ('endovis_labels', 'string', None),
    ('eval_batch_size', 'int', 8),
    ('eval_every', 'int', 0),
    ('image_summary_every', 'int', 1000),
    ('input_height', 'int', None),
    ('input_width', 'int', None),
    ('iterations', 'int', 50000),
    ('joints', 'comma separated list of strings', None),
    ('l2', 'float', 0.0),
    ('label_noise', 'float', 0.01),
    ('labelled_fraction', 'float', 0.8),
    ('learning_rate', 'float', 0.001),
    ('log_every', 'int', 100),
    ('loss_scale_factor', 'float', 1.0),
    ('lr_decay_rate', 'float', 0.1),
    ('lr_decay_steps', 'int', None),
    ('lr_final_fraction', 'float', 0.0),
    ('lr_schedule', 'string enum', 'constant', ('constant', 'cosine', 'step')),
    ('max_checkpoints', 'int', 3),
    ('method', 'string', 'supervised'),
    ('model_dir', 'string', None),
    ('precision', 'string enum', 'float32', ('float32', 'mixed_bfloat16', 'mixed_float16', 'auto')),
    ('profile', 'string', 'quick'),
    ('pseudo_label_dir', 'string', None),
    ('rampup_steps', 'int', 20000),
    ('rmit_crops', 'bool', False),
    ('seed', 'int', 0),
    ('summary_every', 'int', 100),
    ('validation_fraction', 'float', 0.1),
    ('vat_epsilon', 'float', 1.0),
    ('vat_power_iterations', 'int', 1),
    ('vat_power_method', 'string enum', 'exact', ('exact', 'original')),
    ('vat_xi', 'float', 1e-06),
    ('warmup_steps', 'int', 0),
    ('weight_average_decay', 'float', None),
    ('zero_unlabelled_targets', 'bool', False),
]
# Not settings flags: the command's own.
COMMAND_FLAGS = {"model_dir", "distribute", "eval_batch_size", "profile", "endovis_labels"}


def _train_flags(*argv) -> flags.FlagValues:
    """The train command's flags, defined in a fresh FlagValues and parsed from ``argv``."""
    fv = flags.FlagValues()
    train_command.define_flags(fv)
    fv(["train", *argv])
    return fv


def test_train_flags_keep_their_names_types_and_defaults():
    fv = _train_flags()
    assert set(fv) == {row[0] for row in TRAIN_FLAGS} | {"params_override", "allow_changes"}
    for name, kind, default, *enum in TRAIN_FLAGS:
        flag = fv[name]
        assert (flag.flag_type(), flag.default) == (kind, default), name
        if enum:
            assert tuple(flag.parser.enum_values) == enum[0], name
    assert fv["params_override"].flag_type() == "string" and fv.params_override is None
    assert fv["allow_changes"].flag_type() == "comma separated list of strings"
    assert fv.allow_changes == []
    assert set(settings_flags.flag_names()) == {row[0] for row in TRAIN_FLAGS} - COMMAND_FLAGS


def test_flags_build_the_settings_they_name(tmp_path):
    fv = _train_flags("--dataset=rmit", "--input_height=64", "--input_width=80",
                      "--joints=Tip1,Tip2,Shaft", "--vat_epsilon=0.1", "--lr_schedule=cosine",
                      "--noattention", f"--pseudo_label_dir={tmp_path.name}", "--iterations=7")
    settings = settings_flags.settings_from_flags(fv)
    assert settings.dataset == "rmit" and settings.data.input_size == (64, 80)
    assert settings.data.joints == ("Tip1", "Tip2", "Shaft")
    assert settings.vat.epsilon == 0.1 and settings.optimizer.schedule == "cosine"
    assert settings.model.attention is False and settings.loop.iterations == 7
    assert settings.pseudo_label.folder == os.path.abspath(tmp_path.name)
    # Untouched fields keep the paper's defaults.
    assert settings.data.label_noise == 0.01 and settings.loop.batch_size == 5
    assert settings_flags.settings_from_flags(_train_flags()) == S.TrainSettings()
    with pytest.raises(ValueError, match="give all of --input_height, --input_width, or none"):
        settings_flags.settings_from_flags(_train_flags("--input_height=64"))


def test_params_override_sets_typed_fields():
    fv = _train_flags("--params_override=vat.epsilon=0.1,loop.iterations=200,"
                      "data.joints=[Tip1,Shaft],model.dropout=None,data.input_size=[64,80],"
                      "loop.deterministic=true,optimizer.beta_1=0.8")
    settings = settings_flags.settings_from_flags(fv)
    assert settings.vat.epsilon == 0.1 and settings.loop.iterations == 200
    assert isinstance(settings.loop.iterations, int)
    assert settings.data.joints == ("Tip1", "Shaft") and settings.model.dropout is None
    assert settings.data.input_size == (64, 80) and settings.loop.deterministic is True
    assert settings.optimizer.beta_1 == 0.8  # a field without a flag
    # "None" unsets an optional field; "none" is the augmentation policy of that name.
    assert settings_flags.parse_overrides("data.augment=none,loop.best_metric=None") == (
        ("data.augment", "none"), ("loop.best_metric", None))


@pytest.mark.parametrize("text, message", [
    ("vat.epsilom=0.1", r"unknown setting 'vat.epsilom'; did you mean vat.epsilon\?"),
    ("vat_epsilon=0.1", r"unknown setting 'vat_epsilon'; did you mean vat.epsilon"),
    ("loop.iterations=2.5", r"loop.iterations='2.5': expected int"),
    ("loop.deterministic=yes", r"loop.deterministic='yes': expected true or false"),
    ("loop.iterations=0", r"iterations must be >= 1 \(loop.iterations, --iterations\), got 0"),
    ("vat.power_method=taylor", r"unknown VAT power_method 'taylor'"),
    ("data.joints=Tip1", r"data.joints='Tip1': expected a list in brackets"),
    ("data.validation_frames=3", r"unknown setting 'data.validation_frames'"),
    ("vat.epsilon", r"item 'vat.epsilon': expected section.field=value"),
    ("vat.epsilon=1,vat.epsilon=2", r"settings \['vat.epsilon'\] are given more than once"),
])
def test_bad_overrides_are_one_clear_error(text, message):
    with pytest.raises(ValueError, match=message):
        settings_flags.parse_overrides(text)


def test_an_override_and_a_flag_of_the_same_field_is_an_error():
    fv = _train_flags("--vat_epsilon=0.5", "--params_override=vat.epsilon=0.1")
    with pytest.raises(ValueError, match=r"--params_override sets vat.epsilon, and so does "
                                         r"--vat_epsilon: give one of them"):
        settings_flags.settings_from_flags(fv)
    # A flag left at its default does not count as given.
    fv = _train_flags("--params_override=vat.epsilon=0.1")
    assert settings_flags.settings_from_flags(fv).vat.epsilon == 0.1


def test_batch_split_rule():
    assert split_batch(5, 0.8) == (4, 1)  # the paper's 4 + 1
    assert split_batch(10, 0.5) == (5, 5)
    assert split_batch(2, 0.8) == (1, 1)
    for batch, fraction in ((1, 0.8), (2, 0.4), (5, 1.0)):
        with pytest.raises(ValueError, match=rf"batch_size={batch} is too small"):
            split_batch(batch, fraction)
    # The settings and the input pipeline give the same error: the rule is stated once.
    with pytest.raises(ValueError) as from_settings:
        S.resolve(S.TrainSettings(method="vat", loop=S.LoopSettings(batch_size=2),
                                  data=S.DataSettings(labelled_fraction=0.4)))
    with pytest.raises(ValueError) as from_pipeline:
        pipeline.PipelineSettings((32, 40), batch_size=2, label_noise=0.01,
                                  labelled_fraction=0.4).split_batch()
    assert str(from_settings.value) == str(from_pipeline.value)
    assert "= 0 labelled + 2 unlabelled" in str(from_settings.value)
    # Supervised batches are all labelled: no split, batch 1 is fine.
    assert S.resolve(S.TrainSettings(loop=S.LoopSettings(batch_size=1))).labelled_per_batch == 1


@pytest.mark.parametrize("settings, message", [
    (S.TrainSettings(mean_teacher=S.MeanTeacherSettings(ema_decay=1.0)),
     r"mean teacher ema_decay must be in \[0, 1\) \(mean_teacher.ema_decay, --ema_decay\), "
     r"got 1.0"),
    (S.TrainSettings(optimizer=S.OptimizerSettings(weight_average_decay=-0.1)),
     r"weight_average_decay must be in \[0, 1\)"),
    (S.TrainSettings(loop=S.LoopSettings(eval_every=-1)), r"eval_every must be >= 0"),
    (S.TrainSettings(loop=S.LoopSettings(checkpoint_every=0)), r"checkpoint_every must be >= 1"),
    (S.TrainSettings(vat=S.VATSettings(power_iterations=0)), r"VAT power_iterations must be >= 1"),
    (S.TrainSettings(model=S.ModelSettings(dropout=1.0)), r"dropout must be in \[0, 1\)"),
    (S.TrainSettings(model=S.ModelSettings(activation="gelu")), r"unknown activation 'gelu'"),
    (S.TrainSettings(loop=S.LoopSettings(precision="float8")), r"unknown precision 'float8'"),
    (S.TrainSettings(optimizer=S.OptimizerSettings(schedule="linear")),
     r"unknown learning-rate schedule 'linear'"),
    (S.TrainSettings(loop=S.LoopSettings(best_split="train")), r"unknown best_split 'train'"),
    (S.TrainSettings(loop=S.LoopSettings(iterations=2.5)),
     r"loop.iterations, --iterations: expected int, got float 2.5"),
    (S.TrainSettings(data=S.DataSettings(input_size=(0, 40))),
     r"input_size must be >= 1 \(data.input_size, --input_height, --input_width\)"),
    # supervised batches do not split, yet a labelled share must still be a share
    (S.TrainSettings(data=S.DataSettings(labelled_fraction=1.0)),
     r"labelled_fraction must be in \(0, 1\) \(data.labelled_fraction, --labelled_fraction\), "
     r"got 1.0"),
    (S.TrainSettings(data=S.DataSettings(labelled_fraction=0.0)),
     r"labelled_fraction must be in \(0, 1\)"),
    (S.TrainSettings(optimizer=S.OptimizerSettings(learning_rate=0.0)),
     r"learning_rate must be > 0 \(optimizer.learning_rate, --learning_rate\), got 0.0"),
    (S.TrainSettings(optimizer=S.OptimizerSettings(epsilon=0.0)),
     r"epsilon must be > 0 \(optimizer.epsilon\), got 0.0"),
    (S.TrainSettings(optimizer=S.OptimizerSettings(decay_rate=0.0)),
     r"decay_rate must be in \(0, 1\] \(optimizer.decay_rate, --lr_decay_rate\)"),
    (S.TrainSettings(optimizer=S.OptimizerSettings(decay_rate=1.5)),
     r"decay_rate must be in \(0, 1\]"),
    (S.TrainSettings(optimizer=S.OptimizerSettings(final_fraction=1.01)),
     r"final_fraction must be in \[0, 1\] \(optimizer.final_fraction, --lr_final_fraction\)"),
    (S.TrainSettings(vat=S.VATSettings(xi=0.0)), r"VAT xi must be > 0 \(vat.xi, --vat_xi\)"),
    (S.TrainSettings(loop=S.LoopSettings(loss_scale_factor=-1.0)),
     r"loss_scale_factor must be > 0 \(loop.loss_scale_factor, --loss_scale_factor\), got -1.0"),
    (S.TrainSettings(loop=S.LoopSettings(seed=-1)),
     r"seed must be in \[0, 4294967296\) \(loop.seed, --seed\), got -1"),
    (S.TrainSettings(loop=S.LoopSettings(seed=2**32)), r"seed must be in \[0, 4294967296\)"),
    # pseudo-labelling's data settings belong to that method only
    (S.TrainSettings(method="mean_teacher",
                     pseudo_label=S.PseudoLabelSettings(zero_unlabelled_targets=True)),
     r"zero_unlabelled_targets is a setting of method 'pseudo_label'; method 'mean_teacher'"),
    (S.TrainSettings(method="vat", pseudo_label=S.PseudoLabelSettings(folder="/tmp/pl")),
     r"pseudo_label_dir is a setting of method 'pseudo_label'; method 'vat'"),
    (S.TrainSettings(method="pseudo_label", pseudo_label=S.PseudoLabelSettings(
        folder="/tmp/pl", zero_unlabelled_targets=True)),
     r"pseudo_label_dir='/tmp/pl' and zero_unlabelled_targets=True: .*give one of them"),
])
def test_validate_names_the_field_and_its_flag(settings, message):
    with pytest.raises(ValueError, match=message):
        S.resolve(settings)


@pytest.mark.parametrize("section, values", [
    ("data", {"labelled_fraction": 0.999}),
    ("optimizer", {"decay_rate": 1.0, "final_fraction": 1.0, "learning_rate": 1e-12}),
    ("loop", {"seed": 2**32 - 1, "loss_scale_factor": 1e-9}),
    ("vat", {"xi": 1e-12}),
])
def test_values_at_the_edge_of_a_range_are_accepted(section, values):
    section_settings = S.SECTIONS[section](**values)
    resolved = S.resolve(S.TrainSettings(**{section: section_settings}))
    assert {k: getattr(getattr(resolved, section), k) for k in values} == values


def test_every_numeric_setting_has_a_range():
    numeric = [leaf for leaf in S.leaves()
               if S.value_type(leaf.hint)[0] in (int, float, tuple[int, int])]
    unbounded = [leaf.path for leaf in numeric
                 if all(leaf.meta.get(k) is None for k in ("minimum", "above", "maximum", "below"))]
    # validation_fraction's range, (0, 1), is ssl_pose.data.records.check_validation_fraction's
    assert unbounded == ["data.validation_fraction"]


# A settings.json as the train command wrote it before the fields carried their flags.
SETTINGS_JSON = """{
  "data": {"augment": "rmit_heavy", "data_root": null, "input_size": [96, 128],
           "joints": ["Tip1", "Tip2", "Shaft"], "label_noise": 0.01, "labelled_fraction": 0.8,
           "rmit_crops": false, "validation_fraction": 0.1, "validation_frames": 7},
  "dataset": "rmit",
  "loop": {"batch_size": 5, "best_metric": "map_mse", "best_mode": "min",
           "best_split": "validation", "checkpoint_every": 200, "deterministic": false,
           "eval_every": 500, "image_summary_every": 1000, "iterations": 2500, "log_every": 100,
           "loss_scale_factor": 1.0, "max_checkpoints": 3, "precision": "float32", "seed": 0,
           "summary_every": 100},
  "mean_teacher": {"consistency": 1.0, "ema_decay": 0.95, "rampup_steps": 20000},
  "method": "supervised",
  "model": {"activation": "rlrelu", "attention": true, "base_features": 64, "depth": 3,
            "dilation": 1, "dropout": 0.3, "l2": 0.0},
  "optimizer": {"beta_1": 0.9, "beta_2": 0.999, "decay_rate": 0.1, "decay_steps": null,
                "epsilon": 1e-08, "final_fraction": 0.0, "learning_rate": 0.001,
                "schedule": "cosine", "warmup_steps": 0, "weight_average_decay": 0.99},
  "pseudo_label": {"folder": null, "zero_unlabelled_targets": false},
  "vat": {"epsilon": 1.0, "power_iterations": 1, "power_method": "exact", "xi": 1e-06}
}"""


def test_an_existing_settings_json_reads_back_equal():
    values = json.loads(SETTINGS_JSON)
    settings = S.from_dict(values)
    assert settings == S.TrainSettings(
        dataset="rmit",
        model=S.ModelSettings(dropout=0.3),
        optimizer=S.OptimizerSettings(schedule="cosine", weight_average_decay=0.99),
        data=S.DataSettings(input_size=(96, 128), augment="rmit_heavy",
                            joints=("Tip1", "Tip2", "Shaft"), validation_frames=7),
        loop=S.LoopSettings(iterations=2500, checkpoint_every=200, eval_every=500,
                            best_metric="map_mse", best_mode="min"))
    assert json.loads(json.dumps(settings.to_dict())) == values  # the same format written
    assert S.resolve(settings) == settings


def test_run_settings_are_checked_when_the_run_is_defined():
    spec = runs.run("v", "endovis", "vat", settings={"vat.epsilon": 0.1, "model.dropout": 0.3,
                                                     "loop.precision": "float32"})
    # Ordered by the train flag's name, as the cache keys of existing runs were made.
    assert [path for path, _ in spec.settings] == ["model.dropout", "loop.precision",
                                                   "vat.epsilon"]
    assert spec.train_flags == {"dropout": 0.3, "precision": "float32", "vat_epsilon": 0.1}
    with pytest.raises(ValueError, match=r"unknown setting 'vat.epsilom'; did you mean "
                                         r"vat.epsilon"):
        runs.run("v", "endovis", "vat", settings={"vat.epsilom": 0.1})
    with pytest.raises(ValueError, match=r"model.dropout, --dropout: expected float, got str"):
        runs.run("v", "endovis", settings={"model.dropout": "high"})
    with pytest.raises(ValueError, match=r"setting 'optimizer.beta_1' has no train flag"):
        runs.run("v", "endovis", settings={"optimizer.beta_1": 0.8})
    with pytest.raises(ValueError, match=r"\['method'\] are set by the RunSpec's own"):
        runs.run("v", "endovis", settings={"method": "vat"})


def test_profile_settings_are_checked_when_the_profile_is_defined():
    endovis = profiles.get_profile("smoke").dataset("endovis")
    assert settings_flags.to_flags(endovis.overrides("DAU-Net-64-3")) == {
        "base_features": 4, "depth": 3, "input_height": 32, "input_width": 40, "iterations": 3,
        "batch_size": 5, "precision": "float32", "checkpoint_every": 3}
    with pytest.raises(ValueError, match=r"unknown setting 'lr_schedule'; did you mean "
                                         r"optimizer.schedule"):
        profiles.DatasetProfile((32, 40), None, {"DAU-Net-64-3": 4}, 3, 3, 5, "float32",
                                extra=(("lr_schedule", "cosine"),))
    with pytest.raises(ValueError, match=r"unknown precision 'float64'"):
        profiles.DatasetProfile((32, 40), None, {"DAU-Net-64-3": 4}, 3, 3, 5, "float64")


def test_activation_choices_are_the_models():
    from ssl_pose.model import layers

    assert sorted(S.ACTIVATIONS) == sorted(layers.ACTIVATIONS)
