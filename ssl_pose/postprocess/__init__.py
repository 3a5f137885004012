"""Post-processing: raw network output maps -> instruments (docs/method.md section 5).

``parses_multi`` is the one rule choosing the parse of a dataset: the single-instrument arg-max
parse (RMIT, or any spec without limbs) or the multi-instrument parse (EndoVis); ``parse_frame``
applies it to one frame, ``postprocess`` returns only its instruments. Coordinates come out as
(x, y) original-frame pixels. All thresholds and sizes live in ``PostprocessSettings``.
"""
from __future__ import annotations

from ssl_pose.postprocess.common import Instrument
from ssl_pose.postprocess.multi import MultiParse, parse_multi, parse_multi_detailed
from ssl_pose.postprocess.settings import PostprocessSettings
from ssl_pose.postprocess.single import parse_single


def parses_multi(spec) -> bool:
    """Whether ``spec``'s frames take the multi-instrument parse: the spec has limbs and allows
    more than one instrument (EndoVis); else the single-instrument arg-max (RMIT, joint
    subsets without limbs)."""
    return spec.max_instruments > 1 and spec.num_limbs > 0


def parse_frame(maps, tv: float | None, spec,
                settings: PostprocessSettings = PostprocessSettings(), input_size=None,
                frame_size=None) -> tuple[list[Instrument], list | None]:
    """(instruments, limb pairs) of one frame, parsed as ``parses_multi(spec)`` chooses.

    Arguments as ``parse_multi`` (``tv`` gates the connection-map high-boost, None: no gating;
    the single parse ignores it and any connection maps). The limb pairs are
    ``MultiParse.limb_pairs_xy`` of the multi parse, None for the single one.
    """
    if parses_multi(spec):
        parse = parse_multi_detailed(maps, tv, spec, settings, input_size, frame_size)
        return parse.instruments, parse.limb_pairs_xy
    return parse_single(maps, spec, settings, input_size, frame_size), None


def postprocess(maps, spec, settings: PostprocessSettings = PostprocessSettings(),
                tv: float | None = None, input_size=None, frame_size=None) -> list[Instrument]:
    """The instruments of ``parse_frame`` (arguments as there)."""
    return parse_frame(maps, tv, spec, settings, input_size, frame_size)[0]


__all__ = ["Instrument", "MultiParse", "PostprocessSettings", "parse_frame", "parse_multi",
           "parse_multi_detailed", "parse_single", "parses_multi", "postprocess"]
