import numpy as np
import pytest

from ssl_pose import config, viz


def test_overlay_paints_a_joint_peak_in_its_joint_colour():
    spec = config.ENDOVIS_SPEC
    image = np.zeros((4, 5, 3), np.uint8)
    maps = np.zeros((4, 5, 9), np.float32)
    maps[1, 2, spec.joint_index("Head")] = 1.0
    out = viz.overlay_maps(image, maps, spec, alpha=1.0)
    np.testing.assert_array_equal(out[1, 2], viz.JOINT_COLOURS["endovis"]["Head"])
    assert not out[0, 0].any()  # no map, image unchanged
    with pytest.raises(ValueError, match="do not fit"):
        viz.overlay_maps(image, maps[:2], spec)


def test_network_input_range_maps_back_to_uint8():
    np.testing.assert_array_equal(viz.to_uint8_rgb(np.array([[[-1.0, 0.0, 1.0]]])),
                                  [[[0, 128, 255]]])


def test_caption_outline_hugs_the_text():
    image = np.full((40, 300, 3), 128, np.uint8)
    viz.draw_caption(image, "up_2 32x40: 0.01..1.00", (8, 24))
    grey = image[..., 0].astype(int)
    white_cols = np.nonzero((grey > 220).any(axis=0))[0]
    dark_cols = np.nonzero((grey < 40).any(axis=0))[0]
    assert len(white_cols) > 100 and len(dark_cols) > 100
    # The outline is 2 px wide on each side of the text, wherever the text is.
    assert (abs(dark_cols.min() - white_cols.min()) <= 3
            and abs(dark_cols.max() - white_cols.max()) <= 3)
    assert (image[:, 250:] == 128).all()  # nothing drawn past the text
