"""The one settings object of the post-processing (docs/method.md section 5)."""
from __future__ import annotations

import dataclasses

import cv2

BLUR_BORDERS = {"constant": cv2.BORDER_CONSTANT, "reflect101": cv2.BORDER_REFLECT_101}
PARSES = ("paper", "extended")  # how the multi-instrument parse forms instruments


@dataclasses.dataclass(frozen=True)
class PostprocessSettings:
    """Every threshold and size of the post-processing, with the paper's values as defaults.

    All sizes are in pixels of the maps being parsed, and the defaults (sizes and TV band) are
    the paper's for each dataset's own paper input (EndoVis 256 x 320, RMIT 288 x 384, Table 2's
    128 x 128 crops); ``ssl_pose.evaluation.scaled_postprocess`` moves them to another input
    size. The settings take every value as given.

    Attributes:
      single_blur_ksize: Gaussian kernel size of the single-instrument (RMIT) parse (5x5).
      multi_blur_ksize: Gaussian kernel size applied to the joint maps of the multi-instrument
        (EndoVis) parse (21x21).
      boost_blur_ksize: Gaussian kernel size of the high-boost filter ``m + (m - blur(m))``
        applied to the connection maps in the uncertain TV band (21x21).
      blur_sigma: Gaussian sigma of all blurs; 0 lets OpenCV derive it from the kernel size,
        ``0.3 * ((ksize - 1) / 2 - 1) + 0.8``, i.e. 3.5 for 21 and 1.1 for 5, as the original.
      blur_border: how the blurs extend the maps beyond their edge, one of BLUR_BORDERS:
        "constant" (zeros, default) or "reflect101" (OpenCV's default, the original's). The
        mirror image of a peak within about 10 px of the edge adds to it under "reflect101"
        and pulls the blurred maximum onto the edge pixel; End points, where instruments leave
        the frame, often lie there (README, "Evaluation", gives the End error of both on the
        oracle maps of the real EndoVis test labels).
      nms_window: side of the square maximum filter of the non-maximum suppression (20).
      nms_mean_factor / nms_base_thresholds / nms_max_threshold: the peak threshold of joint
        channel ``c`` is ``min(max(nms_mean_factor * mean(map_c), nms_base_thresholds[c]),
        nms_max_threshold)``, computed on the blurred map; one base value per joint channel.
      tv_boost_band: open interval ``(low, high)`` of total variation in which the connection
        maps are high-boosted (the original code's uncertain band 700 < TV < 1000, for
        EndoVis's 256 x 320 x 9 outputs; TV of a fixed-shape peak grows linearly with the
        image scale).
      max_candidates: at most this many peaks per joint channel, the most confident first (k=5).
      min_limb_samples: least number of samples of a line integral (>= 2: both endpoints); a
        segment of length ``L`` pixels is sampled at ``max(min_limb_samples, ceil(L) + 1)``
        evenly spaced points (endpoints included, about one per pixel of length).
      min_limb_score: a Hungarian pair whose mean connection value along the segment is below
        this is dropped (the original kept every pair). 0.1 is the lowest joint peak threshold:
        a pair counts as connected at the level at which a peak counts as detected. A true
        limb of a clean map scores about 1.
      max_instruments: most instruments returned per frame; ``None`` takes
        ``DatasetSpec.max_instruments`` (2 for EndoVis).
      parse: how the multi-instrument parse forms instruments from the kept limb pairs
        (``ssl_pose.postprocess.multi.parse_instruments``), one of PARSES: "paper" (default,
        the paper's, section "Post-processing"; docs/method.md section 5, step 7: limbs
        chained through shared joints, each candidate in at most one instrument, instruments
        of at least one limb) or
        "extended" (also extends instruments through touching joints, which two instruments
        may then share, and keeps a lone joint as a one-joint instrument).
    """

    single_blur_ksize: int = 5
    multi_blur_ksize: int = 21
    boost_blur_ksize: int = 21
    blur_sigma: float = 0.0
    blur_border: str = "constant"
    nms_window: int = 20
    nms_mean_factor: float = 4.0
    nms_base_thresholds: tuple[float, ...] = (0.2, 0.1, 0.1, 0.1, 0.1)
    nms_max_threshold: float = 0.3
    tv_boost_band: tuple[float, float] = (700.0, 1000.0)
    max_candidates: int = 5
    min_limb_samples: int = 2
    min_limb_score: float = 0.1
    max_instruments: int | None = None
    parse: str = "paper"

    def __post_init__(self):
        for name in ("single_blur_ksize", "multi_blur_ksize", "boost_blur_ksize"):
            k = getattr(self, name)
            if k < 1 or k % 2 == 0:
                raise ValueError(f"PostprocessSettings.{name}={k}: expected an odd size >= 1")
        if self.parse not in PARSES:
            raise ValueError(f"PostprocessSettings.parse={self.parse!r}: expected one of {PARSES}")
        if self.blur_border not in BLUR_BORDERS:
            raise ValueError(f"PostprocessSettings.blur_border={self.blur_border!r}: expected one "
                             f"of {tuple(BLUR_BORDERS)}")
        for name, least in (("nms_window", 1), ("max_candidates", 1), ("min_limb_samples", 2)):
            if getattr(self, name) < least:
                raise ValueError(
                    f"PostprocessSettings.{name}={getattr(self, name)}: expected >= {least}")
        if self.max_instruments is not None and self.max_instruments < 1:
            raise ValueError(
                f"PostprocessSettings.max_instruments={self.max_instruments}: "
                f"expected >= 1 or None")
        low, high = self.tv_boost_band
        if not low <= high:
            raise ValueError(f"PostprocessSettings.tv_boost_band={self.tv_boost_band}: "
                             f"expected low <= high")
