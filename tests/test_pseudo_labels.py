import numpy as np
import pytest
import tensorflow as tf

from ssl_pose.data import pseudo_labels


def test_maps_round_trip_through_tensorflow_ops(tmp_path):
    maps = np.linspace(-0.5, 1.5, 4 * 5 * 3, dtype=np.float32).reshape(4, 5, 3)
    path = tmp_path / "m.f16.zlib"
    path.write_bytes(pseudo_labels.encode_maps(maps))
    # The pipeline decodes with TF ops only; both decoders must agree with float16 rounding.
    raw = tf.io.decode_compressed(tf.io.read_file(str(path)), compression_type="ZLIB")
    tf_maps = tf.reshape(tf.io.decode_raw(raw, tf.float16), (4, 5, 3))
    expected = maps.astype(np.float16).astype(np.float32)
    np.testing.assert_array_equal(tf.cast(tf_maps, tf.float32).numpy(), expected)
    np.testing.assert_array_equal(pseudo_labels.decode_maps(path.read_bytes(), (4, 5, 3)), expected)


def test_index_round_trip_and_missing_folder_error(tmp_path):
    label = pseudo_labels.PseudoLabel("endovis", "train", 2, 17, "/x.png", 1234.5,
                                      pseudo_labels.map_file_name("train", 2, 17))
    pseudo_labels.write_index(str(tmp_path), [label], (8, 10, 9), (8, 10), {"rule": "paper"})
    labels, header = pseudo_labels.read_index(str(tmp_path))
    assert labels == [label]
    assert header["map_shape"] == [8, 10, 9]
    assert label.file == "maps/train2/000017.f16.zlib"
    with pytest.raises(FileNotFoundError, match="not a pseudo-label folder.*pseudo_labels.json"):
        pseudo_labels.read_index(str(tmp_path / "nowhere"))
