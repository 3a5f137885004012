"""Predictor: a network (or the oracle) -> output maps -> TV -> parsed instruments.

One ``Predictor`` holds everything that turns frames into predictions for one dataset: the
network (a Keras model, or the *oracle*, which renders the ground-truth maps from a frame
table's labels instead), the dataset spec (its joints), the network input size and the
post-processing settings (``evaluation.EvalSettings``). It serves the evaluate command,
the training loop's periodic evaluation (``ssl_pose.training.periodic_evaluation``),
pseudo-labelling (``ssl_pose.pseudo_labelling``) and the figures:

- ``predict(images)``: one batch of network inputs -> maps, their TV and parsed instruments;
- ``batches(table)``: the ``(index, maps, targets)`` batches of a frame table that
  ``evaluation.evaluate`` consumes; ``predictions(table)`` the same batches parsed;
- ``evaluate(table)``: ``evaluation.evaluate`` of a frame table;
- ``Predictor.from_run_dir(path)``: the model of a run or model directory with the dataset,
  joints and input size its run recorded (``ssl_pose.run_dir``);
  ``Predictor.from_original_checkpoint(path, spec)`` the network of a TF1 checkpoint of the
  original code.

Maps are the raw network output at the input size (no activation), float32 ``(B, H, W, C)``
with ``C = spec.num_maps``; instruments are (x, y) original-frame pixels. The parse is chosen
by ``postprocess.parses_multi``; the post-processing settings are stated for the dataset's
paper input and moved to the input size by ``evaluation.scaled_postprocess``.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Iterator

import keras
import numpy as np
import tensorflow as tf
from absl import logging

from ssl_pose import config, confidence, evaluation, run_dir
from ssl_pose.data import pipeline
from ssl_pose.model import check_input_size
from ssl_pose.postprocess import PostprocessSettings


def output_channels(full_spec: config.DatasetSpec, spec: config.DatasetSpec,
                    num_outputs: int) -> list[int]:
    """Channels of a network with ``num_outputs`` maps that hold ``spec``'s maps, in order.

    A network trained on all of ``full_spec``'s maps gives the channels of ``spec``'s joints
    (``spec = config.with_joints(full_spec, ...)``, without limbs); one trained on ``spec``
    itself gives all. ValueError otherwise.
    """
    if num_outputs == spec.num_maps:
        return list(range(spec.num_maps))
    if num_outputs == full_spec.num_maps and not spec.limbs:
        return [full_spec.joint_index(n) for n in spec.joint_names]
    raise ValueError(f"the model has {num_outputs} output maps; {spec.name} with joints "
                     f"{spec.joint_names} needs {spec.num_maps} (or {full_spec.num_maps})")


@dataclasses.dataclass(frozen=True, eq=False)
class Prediction:
    """A predicted batch: ``maps`` float32 ``(B, H, W, C)`` at the input size, ``tv`` float64
    ``(B,)`` their total variation (``confidence.total_variation_np``), ``frames`` one
    ``evaluation.ParsedFrame`` per frame (instruments in original-frame pixels)."""

    maps: np.ndarray
    tv: np.ndarray
    frames: list


def _inference_fn(model, input_size):
    """``images -> model(images, training=False)`` for float32 ``(B, H, W, 3)`` images at
    ``input_size``: for a Keras model traced once, for any batch size (eager Keras calls cost
    a Python dispatch per layer, and a trace per batch size would trace again for a table's
    shorter last batch); the plain call otherwise."""
    if not isinstance(model, keras.Model):
        return lambda images: model(images, training=False)
    signature = [tf.TensorSpec((None, *input_size, 3), tf.float32)]
    return tf.function(lambda images: model(images, training=False), input_signature=signature)


class Predictor:
    """Predictions of one network, or of the oracle, on one dataset at one input size.

    Args:
      model: a Keras model mapping float32 ``(B, H, W, 3)`` inputs in [-1, 1] to raw maps,
        called with ``training=False`` (traced, for a ``keras.Model``); None for the oracle.
      spec: the DatasetSpec predicted (possibly ``config.with_joints`` of the dataset's): a
        model trained on the whole dataset gives the channels of its joints
        (``output_channels``).
      input_size: (height, width) of the network input (and of the maps) in pixels.
      settings: the post-processing (``postprocess``, ``scale_postprocess_sizes``,
        ``tv_boost``) and, for ``evaluate``, the metric ``rule``.
      batch_size: frames per batch of ``batches``.
      oracle_noise: the oracle's maps get Gaussian noise of this standard deviation.
      seed: seed of that noise (drawn afresh for each ``batches`` call).
      checkpoint: the checkpoint prefix the weights came from, for reports (None if unknown).

    Raises ValueError for an input size that is not two positive integers, a model whose
    outputs do not hold ``spec``'s maps, a batch size below 1 or negative noise.
    """

    def __init__(self, model, spec: config.DatasetSpec, input_size,
                 settings: evaluation.EvalSettings = evaluation.EvalSettings(),
                 batch_size: int = 8, oracle_noise: float = 0.0, seed: int = 0,
                 checkpoint: str | None = None):
        size = tuple(input_size)
        if len(size) != 2 or any(not isinstance(v, (int, np.integer)) or v < 1 for v in size):
            raise ValueError(f"input_size must be (height, width) with positive integers, "
                             f"got {input_size!r}")
        if batch_size < 1:
            raise ValueError(f"batch_size={batch_size}: expected >= 1")
        if oracle_noise < 0:
            raise ValueError(f"oracle_noise={oracle_noise}: expected >= 0")
        self.model, self.spec, self.settings = model, spec, settings
        self.input_size = (int(size[0]), int(size[1]))
        self.batch_size, self.oracle_noise, self.seed = batch_size, oracle_noise, seed
        self.checkpoint = checkpoint
        self._forward = None if model is None else _inference_fn(model, self.input_size)
        self.channels = None if model is None else output_channels(
            config.get_spec(spec.name), spec, int(model.output_shape[-1]))

    @classmethod
    def oracle(cls, spec: config.DatasetSpec, input_size,
               settings: evaluation.EvalSettings = evaluation.EvalSettings(),
               batch_size: int = 8, noise: float = 0.0, seed: int = 0) -> "Predictor":
        """The oracle: the ground-truth maps rendered from the labels (plus ``noise``)."""
        return cls(None, spec, input_size, settings, batch_size, noise, seed)

    @classmethod
    def from_run_dir(cls, path: str, spec: config.DatasetSpec | None = None, input_size=None,
                     settings: evaluation.EvalSettings = evaluation.EvalSettings(),
                     batch_size: int = 8) -> "Predictor":
        """The model of ``path`` (a run or model directory, or a checkpoint prefix in one).

        ``spec`` and ``input_size`` default to what the run recorded (``run_dir.recorded_run``:
        its dataset with its joints, its input size; for a converted original checkpoint: the
        dataset of its conversion.json, all joints, the paper's input size). ValueError when
        ``spec`` is of another dataset than the recorded one, ``path`` holds no checkpoint, its
        model_config.json is missing or unreadable (the message names the file), the network's
        depth cannot take the input size, or its outputs do not hold ``spec``'s maps.
        """
        run = run_dir.recorded_run(path)
        dataset = run_dir.run_dataset(path, None if spec is None else spec.name, config.ENDOVIS)
        if spec is None:
            spec = config.get_spec(dataset)
            if run is not None and run.joints:
                spec = config.with_joints(spec, run.joints)
        size = input_size or (run.input_size if run is not None else spec.input_size)
        model, prefix = run_dir.load_model(path)
        check_input_size(size[0], size[1], run_dir.model_depth(path))
        return cls(model, spec, size, settings, batch_size, checkpoint=prefix)

    @classmethod
    def from_original_checkpoint(cls, path: str, spec: config.DatasetSpec, input_size=None,
                                 settings: evaluation.EvalSettings = evaluation.EvalSettings(),
                                 batch_size: int = 8, ema: bool = False) -> "Predictor":
        """The network of a TF1 checkpoint of the original code (a prefix or its folder: its
        latest, the ``checkpoint`` named), its architecture read from the checkpoint
        (``infer_original_config``), its EMA weights with ``ema``; ``input_size`` defaults to
        the paper's (``spec.input_size``). ValueError when it is no such checkpoint, its tensors
        do not fit, the network's depth cannot take the input size or its outputs do not hold
        ``spec``'s maps."""
        from ssl_pose.model import build_dau_net, load_original_checkpoint
        from ssl_pose.model.original_checkpoint import infer_original_config, original_prefix

        prefix = original_prefix(path)  # once: a folder's latest may change while we load
        cfg = infer_original_config(prefix)
        model = build_dau_net(**cfg)
        report = load_original_checkpoint(model, prefix, ema)
        logging.info("%s", report.summary())
        size = input_size or spec.input_size
        check_input_size(size[0], size[1], cfg["depth"])
        return cls(model, spec, size, settings, batch_size, checkpoint=prefix)

    @property
    def is_oracle(self) -> bool:
        return self.model is None

    def postprocess_settings(self, crops: bool = False) -> PostprocessSettings:
        """The post-processing at the input size (``evaluation.scaled_postprocess``);
        ``crops``: the maps are of Table 2's bounding-box crops."""
        return evaluation.scaled_postprocess(self.settings.postprocess, self.spec,
                                             self.input_size,
                                             self.settings.scale_postprocess_sizes, crops)

    def maps(self, images) -> np.ndarray:
        """The network's float32 ``(B, H, W, spec.num_maps)`` maps of ``(B, H, W, 3)`` inputs
        at the input size. ValueError for the oracle (it has no network) or other shapes."""
        if self.is_oracle:
            raise ValueError("the oracle has no network to run on images: it renders the maps "
                             "of a frame table's labels (Predictor.batches)")
        shape = tuple(images.shape)
        if len(shape) != 4 or shape[1:] != self.input_size + (3,):
            raise ValueError(f"images must be (batch, {self.input_size[0]}, "
                             f"{self.input_size[1]}, 3) network inputs, got shape {shape}")
        maps = tf.cast(self._forward(images), tf.float32).numpy()
        return maps[..., self.channels]

    def parse(self, maps: np.ndarray, tvs: np.ndarray, windows=None, frame_sizes=None) -> list:
        """``evaluation.ParsedFrame`` of each of the ``(B, H, W, C)`` maps with TVs ``(B,)``;
        ``windows``: ``(B, 4)`` frame-pixel crops the maps cover, None for whole frames;
        ``frame_sizes``: ``(B, 2)`` (height, width) of whole frames, None for the dataset's."""
        post = self.postprocess_settings(crops=windows is not None)
        return [evaluation.parse_maps(m, tv, self.spec, post, self.settings.tv_boost,
                                      self.input_size, None if windows is None else windows[i],
                                      None if frame_sizes is None else tuple(frame_sizes[i]))
                for i, (m, tv) in enumerate(zip(maps, tvs))]

    def predict(self, images) -> Prediction:
        """Maps, TV and parsed instruments (original-frame pixels) of a batch of whole-frame
        network inputs (float32 ``(B, H, W, 3)`` in [-1, 1])."""
        maps = self.maps(images)
        tvs = confidence.total_variation_np(maps)
        return Prediction(maps, tvs, self.parse(maps, tvs))

    def batches(self, table: pipeline.FrameTable, with_targets: bool = True
                ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
        """``(index (B,), maps (B, H, W, C), targets or None)`` numpy batches of ``table`` in
        its order, as ``evaluation.evaluate`` consumes them: ``table.records[index[i]]`` is
        the frame of ``maps[i]``; ``targets`` the rendered ground truth (the oracle's maps
        before noise). The oracle reads no image."""
        if self.is_oracle:
            rng = np.random.default_rng(self.seed)
            for batch in pipeline.build_target_dataset(self.spec, table, self.input_size,
                                                       self.batch_size):
                target = batch["targets"].numpy()
                maps = target + rng.normal(0, self.oracle_noise, target.shape).astype(
                    np.float32) if self.oracle_noise else target
                yield batch["index"].numpy(), maps, (target if with_targets else None)
            return
        for batch in pipeline.build_eval_dataset(self.spec, table, self.input_size,
                                                 self.batch_size, with_targets):
            targets = batch["targets"].numpy() if with_targets else None
            yield batch["index"].numpy(), self.maps(batch["image"]), targets

    def predictions(self, table: pipeline.FrameTable
                    ) -> Iterator[tuple[np.ndarray, Prediction]]:
        """``(index (B,), Prediction)`` of each batch of ``table`` (as ``batches``), parsed
        into original-frame pixels (through the table's crop windows, if any)."""
        for index, maps, _ in self.batches(table, with_targets=False):
            tvs = confidence.total_variation_np(maps)
            windows = None if table.windows is None else table.windows[index]
            yield index, Prediction(maps, tvs, self.parse(maps, tvs, windows))

    def evaluate(self, table: pipeline.FrameTable,
                 on_batch: Callable[[int], None] | None = None) -> evaluation.EvaluationResult:
        """``evaluation.evaluate`` of ``table``'s labelled frames under ``settings``; its
        unreadable frames (``table.skipped_records``) count as skipped and their labels as
        misses; ``on_batch`` as there."""
        return evaluation.evaluate(self.batches(table), table.evaluated_records, self.spec,
                                   self.input_size, self.settings, on_batch=on_batch,
                                   windows=table.windows)
