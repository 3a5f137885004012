"""Post-processing: raw network output maps -> instruments (docs/method.md section 5).

``postprocess`` dispatches to the single-instrument arg-max parse (RMIT, or any spec without
limbs) or the multi-instrument parse (EndoVis). Coordinates come out as (x, y) original-frame
pixels. All thresholds and sizes live in ``PostprocessSettings``.
"""
from __future__ import annotations

from ssl_pose.postprocess.common import Instrument
from ssl_pose.postprocess.multi import MultiParse, parse_multi, parse_multi_detailed
from ssl_pose.postprocess.settings import PostprocessSettings
from ssl_pose.postprocess.single import parse_single


def postprocess(maps, spec, settings: PostprocessSettings = PostprocessSettings(),
                tv: float | None = None, input_size=None, frame_size=None) -> list[Instrument]:
    """Instruments of one frame: ``parse_single`` when ``spec.max_instruments == 1`` or the spec
    has no limbs, else ``parse_multi`` (with ``tv`` gating the connection-map high-boost; None
    means no gating). Arguments and results as those functions."""
    if spec.max_instruments == 1 or spec.num_limbs == 0:
        return parse_single(maps, spec, settings, input_size, frame_size)
    return parse_multi(maps, tv, spec, settings, input_size, frame_size)


__all__ = ["Instrument", "MultiParse", "PostprocessSettings", "parse_multi", "parse_multi_detailed",
           "parse_single", "postprocess"]
