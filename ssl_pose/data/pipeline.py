"""tf.data input pipelines: decode -> resize -> targets -> augment -> label noise -> batch.

Three training streams (docs/method.md section 6), each a dataset of batch dicts
``{"image": (B, H, W, 3) float32 in [-1, 1], "targets": (B, H, W, C) float32,
"label_mask": (B,) float32}``:

- ``labelled``: every sample labelled (supervised training);
- ``mixed``: ``int(labelled_fraction * B)`` labelled + the rest unlabelled (mask 0, zero
  targets), for mean teacher and VAT;
- ``pseudo``: the same split, the rest pseudo-labelled (mask 1, soft targets read from a
  pseudo-label folder, see ``ssl_pose.data.pseudo_labels``), for pseudo-labelling.

Every training target (mask 1: labelled, pseudo-labelled, or the original's zero targets) gets
the label noise: one ``u ~ U(-label_noise, label_noise)`` per sample added to every pixel of its
maps. The original code added it to its zero pseudo-targets too; the unlabelled samples of
"mixed" (mask 0, targets unused) stay zero.

Resumable by construction: sample ``i`` of a stream is a pure function of ``(seed, i)`` (its
record comes from a seeded per-epoch permutation, its augmentation from stateless random ops
seeded with ``(seed, i)``), so ``build_train_dataset(..., start_step=N)`` yields exactly the
batches of steps N, N+1, ... of an uninterrupted run. A checkpoint needs only the step.

Evaluation and prediction streams keep record order and carry each sample's record ``index``.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import tensorflow as tf
from absl import logging

from ssl_pose import config, coords
from ssl_pose.data import augment, batches, images, pseudo_labels, targets
from ssl_pose.data.records import FrameRecord

STREAMS = ("labelled", "mixed", "pseudo")
_LABELLED, _UNLABELLED = 0, 1  # stream ids, part of each sample's random seed


@dataclasses.dataclass(frozen=True)
class PipelineSettings:
    """Parameters of the input pipelines.

    ``batch_size``, ``label_noise`` and ``labelled_fraction`` have no defaults here: the
    paper's are those of ``ssl_pose.training.settings`` (``training.data.pipeline_settings``
    passes a run's).

    Attributes:
      input_size: network input (height, width).
      batch_size: samples per batch.
      augment_policy: name of an ``ssl_pose.data.augment`` policy; "none" for evaluation.
      label_noise: half-width of the per-sample uniform label noise; 0 disables.
      labelled_fraction: share of labelled samples in mixed / pseudo batches.
      seed: base seed of every random choice in the pipeline.
      parallel_calls: parallelism of the per-sample map (``tf.data.AUTOTUNE`` by default).
      zero_pseudo_targets: the original's pseudo-labelling behaviour (docs/method.md section 6):
        the "pseudo" stream uses every unlabelled frame, with zero targets plus the label
        noise, instead of the confident pseudo labels. The "mixed" stream ignores it.
    """

    input_size: tuple[int, int]
    batch_size: int = dataclasses.field(kw_only=True)
    augment_policy: str = "none"
    label_noise: float = dataclasses.field(kw_only=True)
    labelled_fraction: float = dataclasses.field(kw_only=True)
    seed: int = 0
    parallel_calls: int = tf.data.AUTOTUNE
    zero_pseudo_targets: bool = False

    def split_batch(self) -> tuple[int, int]:
        """(labelled, other) sample counts of a mixed / pseudo batch (``batches.split_batch``);
        raises if either is 0."""
        return batches.split_batch(self.batch_size, self.labelled_fraction)


@dataclasses.dataclass(frozen=True)
class FrameTable:
    """Records as arrays the pipeline can index: paths, keypoints in input pixels.

    ``records[i]`` is the record of row i; rows whose image failed the integrity scan (or
    could not be decoded into the cache) are not in the table: ``skipped`` says why each was
    left out and ``skipped_records`` holds their records. ``paths[i]`` is the file the pipeline
    reads: the resized-frame cache entry when ``cached``, else the original image.
    """

    records: tuple[FrameRecord, ...]
    paths: np.ndarray  # (N,) str
    keypoints: np.ndarray  # (N, MAX_ANNOTATED_INSTRUMENTS, J, 2) float32 input px, NaN padded
    skipped: tuple[images.ImageProblem, ...]
    input_size: tuple[int, int]
    cached: bool
    windows: np.ndarray | None = None  # (N, 4) int64 crop windows (x0, y0, x1, y1), frame px
    scales: np.ndarray | None = None  # (N, 2) float32 frame px per input px of each crop
    skipped_records: tuple[FrameRecord, ...] = ()

    def __len__(self) -> int:
        return len(self.records)

    @property
    def evaluated_records(self) -> list[FrameRecord]:
        """The labels an evaluation of the table scores: ``records`` (row i is the frame of
        batch index i), then ``skipped_records``, which no batch covers, so that
        ``ssl_pose.evaluation.evaluate`` counts each skipped frame as skipped and its labels as
        misses, as a frame whose decode fails in the pipeline."""
        return list(self.records) + list(self.skipped_records)

    def load_image(self, path: tf.Tensor, window=None) -> tf.Tensor:
        """float32 ``(H, W, 3)`` in [-1, 1] at the table's input size from ``paths[i]``
        (``window``: row i's crop window, needed when the table has crops but no cache)."""
        if self.cached:
            return images.load_cached_frame(path, self.input_size)
        return images.load_frame(path, self.input_size, window)


@dataclasses.dataclass(frozen=True)
class CropSettings:
    """Bounding-box crops of the paper's supplementary (RMIT, Table 2).

    Each frame is cut to the box of its annotated ``joints`` (``rmit.rmit_bounding_box`` with
    ``alpha``; the ground-truth box, as the paper, which simulates a detector) and resized to
    the input size; targets are rendered with the crop's own scale, and predictions map back
    to original-frame pixels through the crop window.
    """

    alpha: float = 1.0
    joints: tuple[str, ...] = ("Tip1", "Tip2", "Shaft")


def crop_geometry(records, spec: config.DatasetSpec, input_size, crop: CropSettings):
    """(windows (N, 4) int64, scales (N, 2) float64) of each record's bounding-box crop.

    Raises ValueError naming a frame whose box joints are all missing (unlabelled frames
    cannot be cropped: the box comes from the labels).
    """
    from ssl_pose.data import rmit

    windows = []
    for r in records:
        if not r.num_instruments:
            raise ValueError(f"{r.image_path}: bounding-box crops need labelled frames")
        full = np.full((rmit.SPEC.num_joints, 2), np.nan)
        for j, name in enumerate(spec.joint_names):
            full[rmit.SPEC.joint_index(name)] = r.keypoints[0, j]
        box = rmit.rmit_bounding_box(full, crop.alpha, crop.joints)
        windows.append(rmit.crop_window(box, spec.frame_size))
    windows = np.asarray(windows, np.int64).reshape(-1, 4)
    h, w = input_size
    scales = np.stack([(windows[:, 2] - windows[:, 0]) / w, (windows[:, 3] - windows[:, 1]) / h],
                      axis=1)
    return windows, scales


def make_frame_table(records, spec: config.DatasetSpec, input_size, what="frames",
                     scan: bool = True, cache_dir: str | None = "default",
                     crop: CropSettings | None = None) -> FrameTable:
    """Scan the records' images, cache them resized, and convert keypoints to input pixels.

    Frames whose file fails :func:`ssl_pose.data.images.scan_images` (or then fails to
    decode) are skipped with a warning and a count. ``scan=False``: labels only, images never
    read (e.g. oracle evaluation). ``cache_dir``: where resized frames are cached
    (``images.cache_frames``; "default" = ``images.default_cache_dir()``, None = decode the
    originals every time, slower, same values). ``crop``: cut each frame to its bounding
    box first (``CropSettings``). Raises ValueError when no frame is left, naming ``what``.
    """
    records = list(records)
    input_size = tuple(int(v) for v in input_size)
    problems = images.scan_images([r.image_path for r in records]) if scan else []
    if problems:
        shown = "; ".join(f"{p.path}: {p.reason}" for p in problems[:5])
        logging.warning("skipping %d of %d %s with unreadable images (%s%s)", len(problems),
                        len(records), what, shown, " ..." if len(problems) > 5 else "")
    bad = {p.path for p in problems}
    kept = [r for r in records if r.image_path not in bad]
    paths = [r.image_path for r in kept]
    windows = scales = None
    if crop is not None:
        windows, scales = crop_geometry(kept, spec, input_size, crop)
    cached = bool(scan and cache_dir and kept)
    if cached:
        cache_dir = images.default_cache_dir() if cache_dir == "default" else cache_dir
        paths, failed = images.cache_frames(paths, input_size, cache_dir, what, windows)
        if failed:
            logging.warning("skipping %d %s that could not be decoded (%s)", len(failed), what,
                            "; ".join(p.path for p in failed[:5]))
            problems += failed
            ok = np.array([p is not None for p in paths])
            kept = [r for r, good in zip(kept, ok) if good]
            paths = [p for p in paths if p is not None]
            if windows is not None:
                windows, scales = windows[ok], scales[ok]
    kept = tuple(kept)
    left_out = {p.path for p in problems}
    skipped_records = tuple(r for r in records if r.image_path in left_out)
    if not kept:
        raise ValueError(f"no readable {what}: all {len(records)} images failed the scan "
                         f"(first: {problems[0].path if problems else 'none given'})")
    max_inst = config.MAX_ANNOTATED_INSTRUMENTS
    kp = np.full((len(kept), max_inst, spec.num_joints, 2), np.nan, np.float32)
    for i, record in enumerate(kept):
        if record.num_instruments > max_inst:
            raise ValueError(f"{record.image_path}: {record.num_instruments} instruments, "
                             f"more than the {max_inst} the pipeline pads to")
        if not record.num_instruments:
            continue
        if windows is None:
            kp[i, : record.num_instruments] = coords.frame_to_input(
                record.keypoints, spec.frame_size, input_size)
        else:  # crop pixels: offset by the window, then the crop's own pixel-centre scale
            x0, y0, x1, y1 = windows[i]
            kp[i, : record.num_instruments] = coords.frame_to_input(
                record.keypoints - np.array([x0, y0], np.float32), (y1 - y0, x1 - x0),
                input_size)
    return FrameTable(kept, np.array(paths), kp, tuple(problems), input_size, cached, windows,
                      None if scales is None else scales.astype(np.float32), skipped_records)


def _sample_seed(base: int, stream: int, index: tf.Tensor) -> tf.Tensor:
    """The stateless seed of sample ``index`` of a stream: shape [2] int64."""
    return tf.stack([tf.constant(base * 8 + stream, tf.int64), tf.cast(index, tf.int64)])


def _record_index(i: tf.Tensor, n: int, base: int, stream: int) -> tf.Tensor:
    """Record of sample ``i``: position ``i % n`` of epoch ``i // n``'s seeded permutation."""
    epoch, pos = i // n, i % n
    seed = tf.stack([tf.constant(base * 8 + stream + 4, tf.int64), epoch])
    return tf.gather(tf.random.experimental.stateless_shuffle(tf.range(n, dtype=tf.int64), seed),
                     pos)


def _label_noise(maps: tf.Tensor, amplitude: float, seed: tf.Tensor) -> tf.Tensor:
    """Add one u ~ U(-amplitude, amplitude) to every pixel of a sample's maps."""
    if amplitude <= 0:
        return maps
    u = tf.random.stateless_uniform((), seed, -amplitude, amplitude)
    return maps + u


class _Loader:
    """Builds per-sample tensors from one FrameTable (closure over its arrays)."""

    def __init__(self, table: FrameTable, spec: config.DatasetSpec, input_size):
        if tuple(input_size) != table.input_size:
            raise ValueError(f"a table made for input size {table.input_size} cannot feed "
                             f"{tuple(input_size)}")
        self.spec, self.input_size, self.table = spec, tuple(input_size), table
        self.paths = tf.constant(table.paths)
        self.keypoints = tf.constant(table.keypoints)
        self.windows = None if table.windows is None else tf.constant(table.windows)
        self.scales = None if table.scales is None else tf.constant(table.scales)

    def image(self, index: tf.Tensor) -> tf.Tensor:
        window = None if self.windows is None else tf.gather(self.windows, index)
        return self.table.load_image(tf.gather(self.paths, index), window)

    def maps(self, index: tf.Tensor) -> tf.Tensor:
        """Target maps of row ``index`` (at a crop's own scale when the table has crops)."""
        scale = None if self.scales is None else tf.gather(self.scales, index)
        return targets.render_targets(tf.gather(self.keypoints, index), self.spec,
                                      self.input_size, scale=scale)

    def sample(self, index: tf.Tensor) -> dict:
        """{"image", "maps", "keypoints"} of table row ``index``, maps rendered from keypoints."""
        return {"image": self.image(index), "maps": self.maps(index),
                "keypoints": tf.gather(self.keypoints, index)}


def _partner_row(row: tf.Tensor, n: int, seed: tf.Tensor) -> tf.Tensor:
    """The random-swap partner of table row ``row`` (int64 scalar) among ``n`` rows: uniform
    over the other ``n - 1`` rows for the stateless ``seed``; ``row`` itself when ``n == 1``."""
    if n == 1:
        return row
    other = tf.random.stateless_uniform((), seed, 0, n - 1, dtype=tf.int64)
    return other + tf.cast(other >= row, tf.int64)


def _augmented(loader: _Loader, n: int, settings: PipelineSettings, stream: int):
    """Map function: sample index i -> augmented labelled sample with label noise.

    ``n`` is the table size; a random-swap partner is another row (uniform over the other
    ``n - 1``; the row itself when it is the only one) drawn from the sample's seed and loaded
    only when the policy draws random swapping for this sample.
    """
    policy = settings.augment_policy
    needs_partner = augment.policy_needs_partner(policy)

    def fn(i):
        seed = _sample_seed(settings.seed, stream, i)
        aug_seed, partner_seed, noise_seed = tf.unstack(
            tf.random.experimental.stateless_split(seed, 3))
        row = _record_index(i, n, settings.seed, stream)
        sample = loader.sample(row)
        partner = None
        if needs_partner:
            partner_index = _partner_row(row, n, partner_seed)
            partner = augment.lazy_partner(policy, aug_seed, lambda: loader.sample(partner_index),
                                           sample)
        sample = augment.apply_policy(sample, policy, aug_seed, partner=partner,
                                      joint_names=loader.spec.joint_names)
        return {
            "image": sample["image"],
            "targets": _label_noise(sample["maps"], settings.label_noise, noise_seed),
            "label_mask": tf.constant(1.0),
        }

    return fn


def _unlabelled(image_fn, n: int, spec, settings: PipelineSettings, stream: int,
                maps_fn=None, zero_targets_supervised: bool = False):
    """Map function for samples without keypoints (unlabelled or pseudo-labelled frames).

    ``image_fn(row) -> (H, W, 3)`` loads row ``row``'s frame; ``maps_fn(row) -> (H, W, C)``
    supplies soft targets (pseudo labels); without it the targets are zeros and the mask 0,
    unless ``zero_targets_supervised`` (the "pseudo" stream with
    ``settings.zero_pseudo_targets``) asks for the original's zero-target supervision.
    Supervised samples (mask 1) get the label noise, as labelled ones do.
    """
    policy = augment.policy_without_keypoint_ops(settings.augment_policy)
    input_size = tuple(settings.input_size)
    empty_kp = tf.fill((config.MAX_ANNOTATED_INSTRUMENTS, spec.num_joints, 2), np.nan)
    supervised = maps_fn is not None or zero_targets_supervised

    def fn(i):
        seed = _sample_seed(settings.seed, stream, i)
        aug_seed, noise_seed = tf.unstack(tf.random.experimental.stateless_split(seed, 2))
        row = _record_index(i, n, settings.seed, stream)
        if maps_fn is not None:
            maps = maps_fn(row)
        else:
            maps = tf.zeros(input_size + (spec.num_maps,), tf.float32)
        sample = {"image": image_fn(row), "maps": maps,
                  "keypoints": empty_kp}
        sample = augment.apply_policy(sample, policy, aug_seed)
        maps = sample["maps"]
        if supervised:
            maps = _label_noise(maps, settings.label_noise, noise_seed)
        return {"image": sample["image"], "targets": maps,
                "label_mask": tf.constant(1.0 if supervised else 0.0)}

    return fn


def _pseudo_maps_fn(folder: str, labels, header, input_size):
    """Row -> float32 soft target maps at ``input_size``, read with TF ops only."""
    files = tf.constant([f"{folder}/{label.file}" for label in labels])
    shape = tuple(header["map_shape"])

    def fn(row):
        raw = tf.io.decode_compressed(tf.io.read_file(tf.gather(files, row)), "ZLIB")
        maps = tf.cast(tf.reshape(tf.io.decode_raw(raw, tf.float16), shape), tf.float32)
        if shape[:2] != tuple(input_size):
            maps = images.resize(maps, input_size)
        return maps

    return fn


# The map functions are written as graph code (no Python control flow on tensors), so tf.data
# traces them as they are: autograph's source conversion of them (augmentation, target
# rendering, frame loading) cost seconds of CPU in every process that built a pipeline.
_graph_fn = tf.autograph.experimental.do_not_convert


SKIPPED_KEY = "skipped_before"


def _stream(n: int, start: int, fn, batch: int, parallel: int) -> tf.data.Dataset:
    """Samples start, start+1, ... mapped by ``fn`` in order and batched.

    A sample whose map fails (an unreadable file) is dropped by tf.data's error skipping,
    which logs the error, and counted: every element holds ``SKIPPED_KEY``, int64, the number
    of samples dropped just before it (0 unless one was), so that the batch's sum is what the
    training loop reports.
    """
    ds = tf.data.Dataset.range(start, np.iinfo(np.int64).max)
    ds = ds.map(_graph_fn(lambda i: (i, fn(i))), num_parallel_calls=parallel,
                deterministic=True)
    ds = ds.ignore_errors(log_warning=True)
    ds = ds.scan(tf.constant(start - 1, tf.int64), _graph_fn(_count_dropped))
    return ds.batch(batch, drop_remainder=True)


def _count_dropped(previous: tf.Tensor, indexed):
    """``scan`` step over ``(sample index, element)``: the element with ``SKIPPED_KEY``, the
    samples between ``previous`` and this one, which error skipping dropped."""
    index, element = indexed
    return index, {**element, SKIPPED_KEY: index - previous - 1}


def build_train_dataset(stream: str, spec: config.DatasetSpec, labelled: FrameTable,
                        settings: PipelineSettings, start_step: int = 0,
                        unlabelled: FrameTable | None = None,
                        pseudo_folder: str | None = None) -> tf.data.Dataset:
    """The infinite training stream ``stream`` (one of STREAMS), from global step ``start_step``.

    Element k is the batch of step ``start_step + k``. ``unlabelled`` is needed by "mixed" and
    by "pseudo" with ``settings.zero_pseudo_targets``; ``pseudo_folder`` by "pseudo" otherwise.
    """
    if stream not in STREAMS:
        raise ValueError(f"unknown stream {stream!r}; expected one of {STREAMS}")
    loader = _Loader(labelled, spec, settings.input_size)
    if stream == "labelled":
        fn = _augmented(loader, len(labelled), settings, _LABELLED)
        ds = _stream(len(labelled), start_step * settings.batch_size, fn, settings.batch_size,
                     settings.parallel_calls)
        return ds.prefetch(tf.data.AUTOTUNE)

    n_lab, n_other = settings.split_batch()
    lab = _stream(len(labelled), start_step * n_lab,
                  _augmented(loader, len(labelled), settings, _LABELLED), n_lab,
                  settings.parallel_calls)
    if stream == "pseudo" and not settings.zero_pseudo_targets:
        if pseudo_folder is None:
            raise ValueError("the pseudo stream needs pseudo_folder (written by "
                             "`python -m experiments.pseudo_label`)")
        labels, header = pseudo_labels.read_index(pseudo_folder)
        if not labels:
            raise ValueError(f"{pseudo_folder}: the pseudo-label index lists no frames")
        paths = tf.constant([label.image_path for label in labels])
        maps_fn = _pseudo_maps_fn(pseudo_folder, labels, header, settings.input_size)
        other_fn = _unlabelled(
            lambda row: images.load_frame(tf.gather(paths, row), settings.input_size),
            len(labels), spec, settings, _UNLABELLED, maps_fn)
        n_rows = len(labels)
    else:
        if unlabelled is None:
            raise ValueError(f"the {stream!r} stream needs unlabelled frames")
        other_fn = _unlabelled(_Loader(unlabelled, spec, settings.input_size).image,
                               len(unlabelled), spec, settings, _UNLABELLED,
                               zero_targets_supervised=stream == "pseudo")
        n_rows = len(unlabelled)
    other = _stream(n_rows, start_step * n_other, other_fn, n_other, settings.parallel_calls)
    ds = tf.data.Dataset.zip(lab, other).map(
        _graph_fn(lambda a, b: {k: tf.concat([a[k], b[k]], axis=0) for k in a}))
    return ds.prefetch(tf.data.AUTOTUNE)


def build_eval_dataset(spec: config.DatasetSpec, table: FrameTable, input_size,
                       batch_size: int, with_targets: bool = True) -> tf.data.Dataset:
    """Frames in table order, no augmentation or noise: {"image", "index"[, "targets"]}."""
    loader = _Loader(table, spec, input_size)

    def fn(i):
        out = {"image": loader.image(i), "index": i}
        if with_targets:
            out["targets"] = loader.maps(i)
        return out

    ds = tf.data.Dataset.range(len(table)).map(
        _graph_fn(fn), num_parallel_calls=tf.data.AUTOTUNE, deterministic=True)
    return ds.ignore_errors(log_warning=True).batch(batch_size).prefetch(tf.data.AUTOTUNE)


def build_target_dataset(spec: config.DatasetSpec, table: FrameTable, input_size,
                         batch_size: int) -> tf.data.Dataset:
    """Rendered ground-truth maps in table order, no images read: {"index", "targets"}."""
    loader = _Loader(table, spec, input_size)

    def fn(i):
        return {"index": i, "targets": loader.maps(i)}

    ds = tf.data.Dataset.range(len(table)).batch(batch_size)
    return ds.map(_graph_fn(fn), num_parallel_calls=tf.data.AUTOTUNE,
                  deterministic=True).prefetch(2)
