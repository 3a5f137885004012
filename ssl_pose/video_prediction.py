"""Pose estimation on the frames of a video: decoding, inference and parsing as a pipeline.

``run`` drives three stages at once, joined by bounded queues (at most ``QUEUE_BATCHES``
batches, with their decoded frames, wait between two stages, which bounds the memory held):
a thread decodes the frames (``ssl_pose.video``) and makes the network inputs
(``images.network_input``: the training pipeline's resize and normalisation); the calling
thread runs the network on batches (TensorFlow releases the GIL in its ops); a thread parses
the maps into instruments in original-frame pixels, each frame at its own size (the
``Predictor``'s parse, through ``ssl_pose.coords``' one pixel mapping), makes the frame's entry
(``frame_entry``) and hands it to a sink, in frame order.

TV bands (``TVBands``), from the thresholds the paper uses, stated for the dataset's paper
output size (``confidence.paper_output_size``) and moved to the network's input size by
``confidence.scale_tv_threshold`` (both by their one source: the pseudo-labelling
``ConfidenceRule`` and the post-processing ``PostprocessSettings.tv_boost_band``):

- ``confident``: the paper's pseudo-labelling rule keeps the frame: TV > 1000 when the parse
  found two or more instruments, TV > 400 for one or none (every RMIT frame);
- ``uncertain``: not confident, but TV above the lower end of the band in which the
  post-processing treats the maps as uncertain and high-boosts the connection maps (700);
  with the paper's values only multi-instrument frames with 700 < TV <= 1000 fall here;
- ``low``: the rest;
- ``nonfinite``: the maps held NaN or Inf (a diverged or overflowing network), so their TV is
  not a number and the parse found no instrument (``evaluation.parse_maps``).

The paper defines no such bands: they name where a frame's TV lies against the thresholds it
uses for pseudo-labelling and for the post-processing.
"""
from __future__ import annotations

import dataclasses
import math
import queue
import threading
from typing import Callable

import numpy as np

from ssl_pose import confidence, coords
from ssl_pose.data import images
from ssl_pose.predictor import Predictor
from ssl_pose.predictions import instrument_entry
from ssl_pose.pseudo_labelling import ConfidenceRule
from ssl_pose.video import Frame, FrameSource

BANDS = ("confident", "uncertain", "low", "nonfinite")
QUEUE_BATCHES = 2
_END = object()


@dataclasses.dataclass(frozen=True)
class TVBands:
    """The TV bands (module docstring) at one output size: ``rule`` the paper's confidence
    rule moved there, ``uncertain_above`` the lower end of the uncertain band there."""

    rule: ConfidenceRule
    uncertain_above: float

    @classmethod
    def of(cls, predictor: Predictor) -> "TVBands":
        """The bands at ``predictor``'s input size, for its dataset."""
        rule = ConfidenceRule(reference_size=confidence.paper_output_size(predictor.spec))
        low = predictor.postprocess_settings().tv_boost_band[0]
        return cls(rule.scaled(predictor.input_size), low)

    def band(self, tv: float, n_instruments: int) -> str:
        """The band of a frame of total variation ``tv`` with ``n_instruments`` parsed."""
        if not math.isfinite(tv):
            return "nonfinite"
        if self.rule.is_confident(tv, n_instruments):
            return "confident"
        return "uncertain" if tv > self.uncertain_above else "low"


def map_values(maps: np.ndarray, instruments: np.ndarray, frame_size, input_size) -> np.ndarray:
    """``(n, J)`` raw value of joint j's map ``maps[..., j]`` (``(H, W, C)`` at ``input_size``)
    at the input pixel nearest to instrument n's joint j (``(n, J, 2)`` frame pixels of a
    ``frame_size`` frame); NaN for a joint not found."""
    xy = coords.frame_to_input(instruments, frame_size, input_size)
    found = ~np.isnan(xy).any(-1)
    col = np.clip(np.rint(np.nan_to_num(xy[..., 0])), 0, input_size[1] - 1).astype(int)
    row = np.clip(np.rint(np.nan_to_num(xy[..., 1])), 0, input_size[0] - 1).astype(int)
    channel = np.broadcast_to(np.arange(instruments.shape[1]), found.shape)
    return np.where(found, maps[row, col, channel], np.nan)


def frame_entry(frame: Frame, maps: np.ndarray, tv: float, parsed, bands: TVBands,
                predictor: Predictor) -> dict:
    """The entry of a decoded frame (``ssl_pose.pose_output``'s schema) from its maps, their TV
    and their parse (``evaluation.ParsedFrame``)."""
    size = frame.image.shape[:2]
    values = map_values(maps, parsed.instruments, size, predictor.input_size)
    instruments = [instrument_entry(kp, score, predictor.spec, map_value=v)
                   for kp, score, v in zip(parsed.instruments, parsed.scores, values)]
    return {"frame": frame.index, "image_path": frame.path, "frame_size": list(size),
            "tv": float(tv), "tv_band": bands.band(float(tv), len(instruments)),
            "instruments": instruments}


def _put(q: queue.Queue, item, stop: threading.Event) -> None:
    while not stop.is_set():
        try:
            q.put(item, timeout=0.1)
            return
        except queue.Full:
            continue


def _get(q: queue.Queue, stop: threading.Event):
    while not stop.is_set():
        try:
            return q.get(timeout=0.1)
        except queue.Empty:
            continue
    return _END


class _Stage(threading.Thread):
    """A daemon thread running ``fn``; an exception is kept in ``error`` and stops the run."""

    def __init__(self, fn: Callable[[], None], stop: threading.Event, name: str):
        super().__init__(daemon=True, name=name)
        self.fn, self.stop, self.error = fn, stop, None

    def run(self) -> None:
        try:
            self.fn()
        except BaseException as error:  # handed to the calling thread
            self.error = error
            self.stop.set()


def _network_inputs(frames: list[Frame], input_size) -> np.ndarray | None:
    decoded = [f.image[..., ::-1] for f in frames if f.image is not None]
    if not decoded:
        return None
    return np.stack([images.network_input(rgb, input_size).numpy() for rgb in decoded])


def run(source: FrameSource, start: int, predictor: Predictor,
        sink: Callable[[Frame, dict | None], None], batch_size: int) -> None:
    """Predicts frames ``start, start + 1, ...`` of ``source`` in batches of ``batch_size``
    decoded frames; ``sink(frame, entry)`` gets every frame in order, with its entry, or None
    for a frame that could not be decoded. Re-raises a stage's error; on an interruption
    (KeyboardInterrupt) the stages stop and it propagates."""
    stop = threading.Event()
    decoded_q, maps_q = queue.Queue(QUEUE_BATCHES), queue.Queue(QUEUE_BATCHES)
    bands = TVBands.of(predictor)

    def decode():
        batch = []
        for frame in source.read(start):
            if stop.is_set():
                return
            batch.append(frame)
            if sum(f.image is not None for f in batch) == batch_size:
                _put(decoded_q, (batch, _network_inputs(batch, predictor.input_size)), stop)
                batch = []
        if batch:
            _put(decoded_q, (batch, _network_inputs(batch, predictor.input_size)), stop)
        _put(decoded_q, _END, stop)

    def parse():
        while (item := _get(maps_q, stop)) is not _END:
            frames, maps = item
            decoded = [f for f in frames if f.image is not None]
            entries = iter(())  # a batch of undecodable frames only has no maps (None)
            if decoded:
                tvs = confidence.total_variation_np(maps)
                parsed = predictor.parse(maps, tvs,
                                         frame_sizes=[f.image.shape[:2] for f in decoded])
                entries = iter(frame_entry(f, m, tv, p, bands, predictor)
                               for f, m, tv, p in zip(decoded, maps, tvs, parsed))
            for frame in frames:
                sink(frame, None if frame.image is None else next(entries))

    stages = [_Stage(decode, stop, "decode"), _Stage(parse, stop, "parse")]
    for stage in stages:
        stage.start()
    try:
        while (item := _get(decoded_q, stop)) is not _END:
            frames, inputs = item
            _put(maps_q, (frames, None if inputs is None else predictor.maps(inputs)), stop)
        _put(maps_q, _END, stop)
        while stages[1].is_alive():
            stages[1].join(timeout=0.1)
    finally:
        stop.set()
    for stage in stages:
        if stage.error is not None:
            raise stage.error
