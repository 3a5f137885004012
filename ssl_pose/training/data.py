"""The training input of a run: which stream of ``ssl_pose.data.pipeline`` each method reads.

supervised -> "labelled" (every sample labelled); mean teacher and VAT -> "mixed"
(``int(0.8 * batch)`` labelled + the rest unlabelled, mask 0); pseudo-labelling -> "pseudo"
(the rest pseudo-labelled from ``pseudo_label.folder``, mask 1, or, with
``pseudo_label.zero_unlabelled_targets``, every unlabelled frame with zero targets plus the label
noise, mask 1: the original code's behaviour). ``data.joints`` keeps only those joints of every
record; ``data.rmit_crops`` cuts the labelled frames to their bounding-box crops.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import tensorflow as tf

from ssl_pose import config
from ssl_pose.data import pipeline, pseudo_labels, sources
from ssl_pose.data.records import select_joints
from ssl_pose.training.methods import REGISTRY
from ssl_pose.training.settings import TrainSettings

STREAM_OF_METHOD = {name: method.stream for name, method in REGISTRY.items()}


def pipeline_settings(settings: TrainSettings) -> pipeline.PipelineSettings:
    """The input-pipeline settings of resolved training ``settings`` (seed = the run's)."""
    return pipeline.PipelineSettings(
        input_size=tuple(settings.data.input_size), batch_size=settings.loop.batch_size,
        augment_policy=settings.data.augment, label_noise=settings.data.label_noise,
        labelled_fraction=settings.data.labelled_fraction, seed=settings.loop.seed,
        zero_pseudo_targets=settings.pseudo_label.zero_unlabelled_targets)


def training_dataset_fn(settings: TrainSettings, source: sources.DataSource
                        ) -> tuple[Callable[[int], tf.data.Dataset], dict]:
    """``(dataset_fn, info)`` for the training split of ``source``.

    ``dataset_fn(start_step)`` is ``pipeline.build_train_dataset`` of the method's stream from
    that step. ``info`` describes the frames used (``labelled`` count, ``others`` text,
    ``skipped`` unreadable count, ``stream``) for the run's log. Raises ValueError before any
    training when the split has no labelled frames, or a semi-supervised method finds no
    unlabelled ones (RMIT has none: the paper trains it supervised only). When
    ``settings.holds_out_validation``, the labelled frames of the validation split
    (``data.validation_fraction``) are left out, whatever ``source`` says.
    """
    if settings.holds_out_validation:
        source = dataclasses.replace(source,
                                     validation_fraction=settings.data.validation_fraction)
    spec = settings.spec
    size = tuple(settings.data.input_size)
    records, _ = sources.load_split(source, "train")
    records = select_joints(records, config.get_spec(settings.dataset), spec)
    crop = pipeline.CropSettings() if settings.data.rmit_crops else None
    labelled = pipeline.make_frame_table([r for r in records if r.labelled], spec, size,
                                         "labelled training frames", crop=crop)
    stream = STREAM_OF_METHOD[settings.method]
    needs_unlabelled = stream == "mixed" or (
        stream == "pseudo" and settings.pseudo_label.zero_unlabelled_targets)
    unlabelled = None
    if needs_unlabelled:
        rest = [r for r in records if not r.labelled]
        if not rest:
            raise ValueError(
                f"method {settings.method!r} needs unlabelled training frames, but "
                f"{source.description} has none (RMIT has none: train it with "
                "--method=supervised; see README.md, 'Training')")
        unlabelled = pipeline.make_frame_table(rest, spec, size, "unlabelled training frames")
    folder = None
    if stream == "pseudo" and not settings.pseudo_label.zero_unlabelled_targets:
        folder = settings.pseudo_label.folder
        others = f"{len(pseudo_labels.read_index(folder)[0])} pseudo-labelled"
    elif unlabelled is not None:
        others = f"{len(unlabelled)} unlabelled" + (
            " (zero targets)" if stream == "pseudo" else "")
    else:
        others = "no unlabelled"
    ps = pipeline_settings(settings)
    info = {"labelled": len(labelled), "others": others, "stream": stream,
            "skipped": len(labelled.skipped) + (len(unlabelled.skipped) if unlabelled else 0)}

    def dataset_fn(start_step: int) -> tf.data.Dataset:
        return pipeline.build_train_dataset(stream, spec, labelled, ps, start_step=start_step,
                                            unlabelled=unlabelled, pseudo_folder=folder)

    return dataset_fn, info
