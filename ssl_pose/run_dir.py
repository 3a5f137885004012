"""A run directory: the files training writes, their names, and their readers.

    <run>/settings.json                   every resolved training setting (``TrainSettings``)
                                          and the changes made when the run was resumed
    <run>/model_config.json               the ``build_dau_net`` keyword arguments
    <run>/checkpoint, <run>/ckpt-<step>.*  training checkpoints (``tf.train.CheckpointManager``)
    <run>/best/                           weights of the best periodic evaluation, with its own
                                          model_config.json and best.json (metric, value, step)
    <run>/averaged/                       the weight average at the end of training, with its
                                          own model_config.json
    <run>/train/                          TensorBoard summaries

A *model directory* holds ``model_config.json`` and ``tf.train.Checkpoint`` files whose ``model``
attribute holds the weights: a run directory, its ``best/`` or ``averaged/``, or the folder
``experiments.convert_checkpoint`` writes for an original TF1 checkpoint (with its
``conversion.json``: the source, the dataset, what loaded). Commands take a model directory
(its latest checkpoint) or one checkpoint prefix in it.

A model directory's *run* is the folder whose ``settings.json`` describes how its weights were
trained: the model directory itself, or for ``best/`` and ``averaged/`` the run directory
above them. ``recorded_run`` reads from it what every command loading the model needs (the
dataset, the input size, the joints); a converted original checkpoint has none, and
``run_dataset`` takes its dataset from ``conversion.json``.
"""
from __future__ import annotations

import dataclasses
import inspect
import json
import os

import keras
import tensorflow as tf

from ssl_pose.jsonfile import read_json, write_json
from ssl_pose.model.dau_net import build_dau_net

SETTINGS_FILE = "settings.json"
MODEL_CONFIG_FILE = "model_config.json"
CHECKPOINT_PREFIX = "ckpt"
BEST_DIR = "best"
BEST_STATE = "best.json"
AVERAGED_DIR = "averaged"
SUMMARY_DIR = "train"
CONVERSION_FILE = "conversion.json"
_DOC = "see README.md, 'Training'"
_BUILD_PARAMETERS = inspect.signature(build_dau_net).parameters
_BUILD_ARGS = tuple(_BUILD_PARAMETERS)


def model_dir_of(checkpoint: str) -> str:
    """The model directory of ``checkpoint``: itself if it is a directory, else the folder of
    the checkpoint prefix."""
    return checkpoint if os.path.isdir(checkpoint) else os.path.dirname(checkpoint) or "."


def run_dir_of(checkpoint: str) -> str | None:
    """The run directory whose ``settings.json`` describes ``checkpoint`` (a model directory
    or prefix): the model directory, or the run above ``best/`` / ``averaged/``; None when
    there is none (e.g. a converted original checkpoint)."""
    model_dir = os.path.abspath(model_dir_of(checkpoint))
    if os.path.isfile(os.path.join(model_dir, SETTINGS_FILE)):
        return model_dir
    parent = os.path.dirname(model_dir)
    if (os.path.basename(model_dir) in (BEST_DIR, AVERAGED_DIR)
            and os.path.isfile(os.path.join(parent, SETTINGS_FILE))):
        return parent
    return None


# --- model_config.json ---------------------------------------------------------------------
def save_model_config(directory: str, config: dict) -> str:
    """Writes ``config`` (``build_dau_net`` keyword arguments) to ``directory/model_config.json``.

    Creates ``directory`` if needed; returns the file path. Raises ValueError for unknown keys.
    """
    unknown = sorted(set(config) - set(_BUILD_ARGS))
    if unknown:
        raise ValueError(f"unknown model config keys {unknown}; expected a subset of {_BUILD_ARGS}")
    os.makedirs(directory, exist_ok=True)
    return write_json(os.path.join(directory, MODEL_CONFIG_FILE), config, sort_keys=True)


def load_model_config(directory: str) -> dict:
    """Reads ``directory/model_config.json``; ValueError naming the file if absent or invalid."""
    path = os.path.join(directory, MODEL_CONFIG_FILE)
    if not os.path.isfile(path):
        raise ValueError(f"no {MODEL_CONFIG_FILE} in {directory!r}: expected a model directory "
                         f"written by training or experiments.convert_checkpoint ({_DOC})")
    with open(path) as f:
        try:
            config = json.load(f)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path} is not valid JSON ({e}); {_DOC}") from None
    if not isinstance(config, dict) or set(config) - set(_BUILD_ARGS):
        raise ValueError(f"{path} must hold a JSON object with keys among {_BUILD_ARGS}, "
                         f"got {config!r} ({_DOC})")
    return config


def model_depth(checkpoint: str) -> int:
    """The network depth (resolution levels) of ``checkpoint``'s model: its model directory's
    model_config.json, or ``build_dau_net``'s default when the file does not say."""
    config = load_model_config(model_dir_of(checkpoint))
    return int(config.get("depth", _BUILD_PARAMETERS["depth"].default))


def build_from_model_dir(directory: str) -> keras.Model:
    """Builds a fresh (untrained) DAU-Net from ``directory/model_config.json``."""
    return build_dau_net(**load_model_config(directory))


# --- checkpoints ---------------------------------------------------------------------------
def resolve_checkpoint(path: str) -> str:
    """The TF2 checkpoint prefix that ``path`` (a prefix, or a directory: its latest) names.

    Raises ValueError naming ``path`` when it holds no checkpoint or a TF1 name-based one.
    """
    if os.path.isdir(path):
        prefix = tf.train.latest_checkpoint(path)
        if prefix is None:
            raise ValueError(f"no checkpoint in directory {path!r}: expected a 'checkpoint' "
                             f"state file written by tf.train.Checkpoint.save ({_DOC})")
    elif os.path.isfile(path + ".index"):
        prefix = path
    else:
        raise ValueError(f"checkpoint {path!r} does not exist: expected a directory or a "
                         f"checkpoint prefix with a {path}.index file ({_DOC})")
    reader = tf.train.load_checkpoint(prefix)
    if "_CHECKPOINTABLE_OBJECT_GRAPH" not in reader.get_variable_to_shape_map():
        raise ValueError(f"{prefix!r} is a TF1 name-based checkpoint; convert it first with "
                         f"python -m experiments.convert_checkpoint ({_DOC})")
    return prefix


def restore_weights(model: keras.Model, checkpoint: str) -> str:
    """Restores ``model`` from the ``model`` attribute of a ``tf.train.Checkpoint``.

    ``checkpoint`` is a prefix or a directory (latest checkpoint). Other saved objects
    (optimizer, step, teacher, ...) are ignored. TF2 checkpoints of Keras 3 functional models
    match layers by position, not by name, so ``model`` must be built from the same config
    (``model_config.json`` beside the checkpoint; ``load_model`` does that). A variable with a
    different shape raises ValueError; a model variable absent from the checkpoint raises
    AssertionError naming it. Returns the prefix.
    """
    prefix = resolve_checkpoint(checkpoint)
    status = tf.train.Checkpoint(model=model).restore(prefix).expect_partial()
    status.assert_existing_objects_matched()
    return prefix


def load_model(checkpoint: str) -> tuple[keras.Model, str]:
    """Rebuilds the model of a checkpoint directory or prefix and restores its weights.

    The config is read from the model directory. Returns (model, checkpoint prefix).
    """
    resolve_checkpoint(checkpoint)
    model = build_from_model_dir(model_dir_of(checkpoint))
    return model, restore_weights(model, checkpoint)


# --- settings.json -------------------------------------------------------------------------
# settings.json holds ``TrainSettings.to_dict()`` of the run's current settings and, once a
# resumed run changed one, the list CHANGES_KEY of ``{"step", "setting", "old", "new"}``
# (oldest first): the setting (a dotted field name) had value "old" for the steps before
# "step" and "new" from it on.
CHANGES_KEY = "changes"
CHANGE_KEYS = ("new", "old", "setting", "step")


def write_settings(run_dir: str, settings: dict, changes: list | tuple = ()) -> str:
    """Writes a run's resolved settings (``TrainSettings.to_dict()``) and, when there are any,
    its ``changes`` at resumptions to its settings.json; returns the path."""
    values = {**settings, CHANGES_KEY: list(changes)} if changes else settings
    return write_json(os.path.join(run_dir, SETTINGS_FILE), values, sort_keys=True)


def read_settings(run_dir: str) -> tuple[dict, list[dict]]:
    """``(settings, changes)`` of ``run_dir/settings.json`` (see ``write_settings``): the
    current settings (``TrainSettings.to_dict()`` form) and the changes made at resumptions
    (empty when none). ValueError naming the file when it is absent, not JSON, not an object,
    or its changes are not a list of ``{step, setting, old, new}`` objects."""
    path = os.path.join(run_dir, SETTINGS_FILE)
    expected = f"expected the JSON object of every setting that training writes ({_DOC})"
    try:
        with open(path, encoding="utf-8") as f:
            values = json.load(f)
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot read {path} ({type(e).__name__}: {e}); {expected}") from None
    if not isinstance(values, dict):
        raise ValueError(f"{path} holds a {type(values).__name__}, not an object; {expected}")
    changes = values.pop(CHANGES_KEY, [])
    if not isinstance(changes, list) or not all(
            isinstance(c, dict) and sorted(c) == list(CHANGE_KEYS) for c in changes):
        raise ValueError(f"{path}: {CHANGES_KEY!r} must be a list of objects with the keys "
                         f"{', '.join(CHANGE_KEYS)}, got {changes!r}")
    return values, changes


@dataclasses.dataclass(frozen=True)
class RecordedRun:
    """What a run directory's settings.json says about how its weights were trained.

    ``directory``: the run directory; ``dataset``: "endovis" or "rmit"; ``input_size``:
    (height, width) of the network input in pixels; ``joints``: the joint subset trained on, or
    None for all; ``data``: the whole ``data`` section (``DataSettings`` fields).
    """

    directory: str
    dataset: str
    input_size: tuple[int, int]
    joints: tuple[str, ...] | None
    data: dict


def recorded_run(checkpoint: str) -> RecordedRun | None:
    """The ``RecordedRun`` of ``checkpoint`` (model directory or prefix; ``run_dir_of``), or
    None when it has no settings.json. ValueError naming the file when it is unreadable or
    lacks the dataset or the input size."""
    run_dir = run_dir_of(checkpoint)
    if run_dir is None:
        return None
    path = os.path.join(run_dir, SETTINGS_FILE)
    try:
        with open(path, encoding="utf-8") as f:
            settings = json.load(f)
        data = settings["data"]
        dataset, size = settings["dataset"], data["input_size"]
        input_size = (int(size[0]), int(size[1]))
    except (OSError, ValueError, KeyError, TypeError, IndexError) as e:
        raise ValueError(f"{path} is unreadable or lacks the dataset / data.input_size a "
                         f"training run records ({type(e).__name__}: {e}); {_DOC}") from None
    joints = data.get("joints")
    return RecordedRun(run_dir, dataset, input_size, tuple(joints) if joints else None, data)


def run_dataset(checkpoint: str, dataset: str | None, default: str) -> str:
    """The dataset to use ``checkpoint``'s model on: the one its run recorded
    (``recorded_run``) or, for a converted original checkpoint, its ``conversion.json``'s;
    else ``dataset``, else ``default``. ValueError when ``dataset`` names another dataset than
    the one recorded."""
    run = recorded_run(checkpoint)
    if run is not None:
        recorded, source = run.dataset, os.path.join(run.directory, SETTINGS_FILE)
    else:
        source = os.path.join(model_dir_of(checkpoint), CONVERSION_FILE)
        recorded = (read_json(source) or {}).get("dataset") if os.path.isfile(source) else None
    if recorded is None:
        return dataset or default
    if dataset is not None and dataset != recorded:
        raise ValueError(f"--dataset={dataset} but the model of {checkpoint!r} is for "
                         f"{recorded} ({source}); omit --dataset or give {recorded}")
    return recorded
