import numpy as np
import pytest

from ssl_pose import config, coords


def test_endovis_channels_are_joints_then_limbs():
    spec = config.ENDOVIS_SPEC
    assert spec.num_maps == 9
    assert spec.joint_names[spec.limbs[2][0]] == "Head"
    assert spec.joint_names[spec.limbs[3][1]] == "End"
    assert spec.unseen_test_sequences == (5, 6)


def test_unknown_dataset_names_the_choices():
    with pytest.raises(ValueError, match="unknown dataset 'cholec'.*endovis"):
        config.get_spec("cholec")


def test_pixel_centre_mapping_round_trips_and_aligns_centres():
    frame, inp = (576, 720), (256, 320)
    # The centre of the first input pixel covers frame pixels 0..2.25: its centre is 0.625.
    np.testing.assert_allclose(coords.input_to_frame([0.0, 0.0], frame, inp), [0.625, 0.625])
    xy = np.array([[10.0, 500.0], [np.nan, 3.0]])
    back = coords.input_to_frame(coords.frame_to_input(xy, frame, inp), frame, inp)
    np.testing.assert_allclose(back, xy)
    assert np.isnan(back[1, 0])


def test_three_point_rmit_keeps_tips_and_shaft_in_order():
    spec = config.with_joints(config.RMIT_SPEC, ["Shaft", "Tip1", "Tip2"])
    assert spec.joint_names == ("Tip1", "Tip2", "Shaft") and spec.num_maps == 3
    sub = config.with_joints(config.ENDOVIS_SPEC, ["Head", "Shaft", "End"])
    assert sub.limbs == ((0, 1), (1, 2))  # (Head, Shaft), (Shaft, End) renumbered
    with pytest.raises(ValueError, match="unknown joint 'Wrist'"):
        config.with_joints(config.RMIT_SPEC, ["Wrist"])
