"""TensorBoard summaries of a training run (``<model_dir>/train``).

Scalars, every ``summary_every`` steps: every loss term (``loss/<term>``), the learning rate,
the method's extra scalars (mean teacher's ramp-up and consistency weights, ``method/...``) and
the total-variation statistics of the current batch's inference-mode outputs
(``tv/mean|min|max``; TV as in ``ssl_pose.confidence``, at network resolution).
Images, every ``image_summary_every`` steps, of the first samples of the current batch: the
input, the target maps and the inference-mode predicted maps (``joints`` = max over joint
channels, ``limbs`` = max over connection channels, clipped to [0, 1]), and every attention
gate's map.

The events are written with TensorFlow's own summary ops and the metadata of TensorBoard's
scalar and image plugins, so writing needs no TensorBoard install; viewing them does
(``pip install tensorboard; tensorboard --logdir <model_dir>``).
"""
from __future__ import annotations

import os

import tensorflow as tf

from tensorflow.core.framework import summary_pb2

from ssl_pose import config
from ssl_pose.confidence import total_variation
from ssl_pose.model import attention_model

SUMMARY_SUBDIR = "train"
MAX_IMAGES = 3


def channel_groups(spec: config.DatasetSpec) -> dict[str, list[int]]:
    """Names of the displayed map groups -> channel indices (joints; limbs when any)."""
    groups = {"joints": list(range(spec.num_joints))}
    if spec.num_limbs:
        groups["limbs"] = list(range(spec.num_joints, spec.num_maps))
    return groups


def map_images(maps: tf.Tensor, spec: config.DatasetSpec) -> dict[str, tf.Tensor]:
    """(B, H, W, C) maps -> {group: (B, H, W, 1) float32 in [0, 1]} (max over the group)."""
    maps = tf.cast(maps, tf.float32)
    return {name: tf.clip_by_value(
        tf.reduce_max(tf.gather(maps, idx, axis=-1), axis=-1, keepdims=True), 0.0, 1.0)
        for name, idx in channel_groups(spec).items()}


def tv_statistics(maps: tf.Tensor) -> dict[str, tf.Tensor]:
    """Mean, min and max over the batch of the per-sample TV of (B, H, W, C) maps."""
    tv = total_variation(tf.cast(maps, tf.float32))
    return {"tv/mean": tf.reduce_mean(tv), "tv/min": tf.reduce_min(tv),
            "tv/max": tf.reduce_max(tv)}


def _metadata(plugin: str) -> bytes:
    return summary_pb2.SummaryMetadata(
        plugin_data=summary_pb2.SummaryMetadata.PluginData(plugin_name=plugin)
    ).SerializeToString()


SCALAR_METADATA = _metadata("scalars")
IMAGE_METADATA = _metadata("images")


def write_scalar(name: str, value, step: int) -> None:
    """One scalar event in the default writer (TensorBoard's scalar plugin format)."""
    tf.summary.write(name, tf.cast(value, tf.float32), step=step, metadata=SCALAR_METADATA)


def write_images(name: str, images, step: int, max_outputs: int = MAX_IMAGES) -> None:
    """PNG-encode (B, H, W, 1|3) float images in [0, 1] as one image-plugin event."""
    images = tf.convert_to_tensor(images)[:max_outputs]
    pngs = tf.map_fn(lambda im: tf.io.encode_png(tf.image.convert_image_dtype(
        tf.clip_by_value(im, 0.0, 1.0), tf.uint8, saturate=True)),
        tf.cast(images, tf.float32), fn_output_signature=tf.string)
    shape = tf.shape(images)
    header = tf.strings.as_string([shape[2], shape[1]])
    tf.summary.write(name, tf.concat([header, pngs], 0), step=step, metadata=IMAGE_METADATA)


class TrainingSummaries:
    """Writes the summaries of one run; a no-op writer when ``enabled`` is False (non-chief)."""

    def __init__(self, model_dir: str, model, spec: config.DatasetSpec, enabled: bool = True):
        self.model = model
        self.spec = spec
        self.enabled = enabled
        self.writer = (tf.summary.create_file_writer(os.path.join(model_dir, SUMMARY_SUBDIR))
                       if enabled else tf.summary.create_noop_writer())
        try:
            self.attention = attention_model(model)
        except ValueError:
            self.attention = None

    def scalars(self, step: int, values: dict) -> None:
        """Write ``{name: float}`` at ``step``."""
        with self.writer.as_default(step=step):
            for name, value in values.items():
                write_scalar(name, value, step)

    def batch_scalars(self, step: int, batch: dict) -> dict:
        """TV statistics of the inference-mode outputs for ``batch``; written and returned."""
        predictions = self.model(batch["image"], training=False)
        stats = {k: float(v) for k, v in tv_statistics(predictions).items()}
        self.scalars(step, stats)
        return stats

    def images(self, step: int, batch: dict) -> None:
        """Write input, target, predicted and attention images of ``batch``'s first samples."""
        images = batch["image"][:MAX_IMAGES]
        predictions = self.model(images, training=False)
        with self.writer.as_default(step=step):
            write_images("input", (tf.cast(images, tf.float32) + 1.0) / 2.0, step)
            for name, img in map_images(batch["targets"][:MAX_IMAGES], self.spec).items():
                write_images(f"targets/{name}", img, step)
            for name, img in map_images(predictions, self.spec).items():
                write_images(f"predictions/{name}", img, step)
            if self.attention is not None:
                for name, gate in self.attention(images, training=False).items():
                    write_images(f"attention/{name}", gate, step)

    def flush(self) -> None:
        self.writer.flush()
