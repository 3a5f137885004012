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
    np.testing.assert_array_equal(viz.to_uint8_rgb(np.array([[[-1.0, 0.0, 1.0]]])), [[[0, 128, 255]]])
