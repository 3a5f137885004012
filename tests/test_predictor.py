"""ssl_pose.predictor: a network or the oracle -> maps, TV and parsed instruments in frame pixels,
its run-directory loader, and the commands and loop that evaluate through it."""
import dataclasses
import json
import os

import numpy as np
import pytest
import tensorflow as tf

from ssl_pose import config, run_dir
from ssl_pose.data import pipeline, pseudo_labels, sources
from ssl_pose.data.records import FrameRecord
from ssl_pose.model import build_dau_net
from ssl_pose.postprocess import parses_multi
from ssl_pose.predictor import Predictor, output_channels
from ssl_pose.pseudo_labelling import ConfidenceRule, write_pseudo_labels

ENDOVIS, RMIT = config.ENDOVIS_SPEC, config.RMIT_SPEC
RMIT_SIZE = (48, 64)  # RMIT's 480 x 640 frames / 10: input pixel u is frame pixel 10 u + 4.5
ENDOVIS_SIZE = (64, 80)  # EndoVis's 576 x 720 frames / 9: input pixel u is frame pixel 9 u + 4
THREE = config.with_joints(RMIT, ["Tip1", "Tip2", "Shaft"])


class ConstantNet:
    """A network stand-in: returns ``maps`` (C channels) for every image, whatever it shows."""

    def __init__(self, maps):
        self.maps = np.asarray(maps, np.float32)
        self.output_shape = (None,) + self.maps.shape

    def __call__(self, images, training=False):
        assert training is False
        return tf.constant(np.repeat(self.maps[None], int(images.shape[0]), axis=0))


def _peaks(size, channels, rows_cols):
    """(H, W, channels) zeros with a 1.0 at ``rows_cols[c]`` (row, col) of each channel c."""
    maps = np.zeros(size + (channels,), np.float32)
    for c, (r, col) in enumerate(rows_cols):
        maps[r, col, c] = 1.0
    return maps


def _images(n, size):
    return tf.zeros((n,) + size + (3,), tf.float32)


def _record(spec, sequence, frame, keypoints, split="test"):
    """A labelled frame of ``spec``'s joints whose image does not exist (the oracle reads none)."""
    keypoints = np.asarray(keypoints, np.float32).reshape(-1, spec.num_joints, 2)
    return FrameRecord(spec.name, split, sequence, frame, f"/nowhere/{sequence}_{frame}.png",
                       keypoints, tuple(f"tool{i}" for i in range(len(keypoints))), True)


# --- predict: one batch of images --------------------------------------------------------------

def test_predict_gives_maps_tv_and_the_arg_max_in_frame_pixels():
    rows_cols = [(5, 7), (20, 30), (40, 60), (10, 2)]  # Tip1, Tip2, Shaft, End
    prediction = Predictor(ConstantNet(_peaks(RMIT_SIZE, 4, rows_cols)), RMIT,
                           RMIT_SIZE).predict(_images(2, RMIT_SIZE))
    assert prediction.maps.shape == (2, 48, 64, 4) and prediction.maps.dtype == np.float32
    # One interior unit peak per channel: 4 neighbour steps of 1 each, 4 channels.
    np.testing.assert_array_equal(prediction.tv, [16.0, 16.0])
    expected = [[10 * c + 4.5, 10 * r + 4.5] for r, c in rows_cols]
    for frame in prediction.frames:
        np.testing.assert_allclose(frame.instruments, [expected])
        assert frame.limb_pairs is None  # RMIT takes the single-instrument parse


def test_a_whole_dataset_network_predicts_a_joint_subset_from_its_channels():
    rows_cols = [(5, 7), (20, 30), (40, 60), (10, 2)]
    net = ConstantNet(_peaks(RMIT_SIZE, 4, rows_cols))
    predictor = Predictor(net, THREE, RMIT_SIZE)
    assert predictor.channels == [0, 1, 2]
    prediction = predictor.predict(_images(1, RMIT_SIZE))
    np.testing.assert_array_equal(prediction.maps[0], net.maps[..., :3])
    np.testing.assert_allclose(prediction.frames[0].instruments,
                               [[[74.5, 54.5], [304.5, 204.5], [604.5, 404.5]]])


def test_output_channels_name_the_mismatch():
    assert output_channels(RMIT, THREE, 3) == [0, 1, 2]
    assert output_channels(RMIT, config.with_joints(RMIT, ["Tip2", "End"]), 4) == [1, 3]
    with pytest.raises(ValueError, match=r"the model has 5 output maps; endovis .* needs 9"):
        output_channels(ENDOVIS, ENDOVIS, 5)
    with pytest.raises(ValueError, match="the model has 4 output maps; endovis"):
        Predictor(ConstantNet(np.zeros((32, 40, 4))), ENDOVIS, (32, 40))


def test_bad_input_is_one_clear_error():
    net = ConstantNet(np.zeros(RMIT_SIZE + (4,)))
    with pytest.raises(ValueError, match=r"input_size must be \(height, width\).*got \(48,\)"):
        Predictor(net, RMIT, (48,))
    with pytest.raises(ValueError, match="batch_size=0: expected >= 1"):
        Predictor(net, RMIT, RMIT_SIZE, batch_size=0)
    with pytest.raises(ValueError, match="oracle_noise=-0.1: expected >= 0"):
        Predictor.oracle(RMIT, RMIT_SIZE, noise=-0.1)
    with pytest.raises(ValueError, match=r"images must be \(batch, 48, 64, 3\).*\(1, 32, 40, 3\)"):
        Predictor(net, RMIT, RMIT_SIZE).predict(_images(1, (32, 40)))
    with pytest.raises(ValueError, match="the oracle has no network"):
        Predictor.oracle(RMIT, RMIT_SIZE).predict(_images(1, RMIT_SIZE))


# --- the oracle over a frame table -------------------------------------------------------------

def _endovis_instrument(x0):
    """One EndoVis instrument at input pixels (x, y) = (x0 + dx, y), mapped to frame pixels."""
    xy = np.array([[x0 - 4, 12], [x0 + 4, 12], [x0, 18], [x0, 32], [x0, 46]], np.float64)
    return 9 * xy + 4


def test_oracle_parses_two_instruments_back_to_their_labels():
    left, right = _endovis_instrument(20), _endovis_instrument(60)
    records = [_record(ENDOVIS, 5, 1, [left, right]), _record(ENDOVIS, 5, 2, [left])]
    table = pipeline.make_frame_table(records, ENDOVIS, ENDOVIS_SIZE, scan=False)
    predictor = Predictor.oracle(ENDOVIS, ENDOVIS_SIZE, batch_size=1)
    assert parses_multi(ENDOVIS) and not parses_multi(RMIT) and not parses_multi(THREE)
    batches = list(predictor.predictions(table))
    assert [list(index) for index, _ in batches] == [[0], [1]]
    two, one = (p.frames[0] for _, p in batches)
    assert sorted(two.instruments[:, 0, 0]) == [left[0, 0], right[0, 0]]
    for found in two.instruments:
        np.testing.assert_array_equal(found, left if found[0, 0] == left[0, 0] else right)
    np.testing.assert_array_equal(one.instruments, [left])
    assert len(two.limb_pairs) == ENDOVIS.num_limbs


def test_oracle_evaluation_recovers_every_label_and_noise_is_seeded():
    left, right = _endovis_instrument(20), _endovis_instrument(60)
    records = [_record(ENDOVIS, 5, 1, [left, right]), _record(ENDOVIS, 1, 2, [right])]
    table = pipeline.make_frame_table(records, ENDOVIS, ENDOVIS_SIZE, scan=False)
    result = Predictor.oracle(ENDOVIS, ENDOVIS_SIZE).evaluate(table)
    assert result.map_mse == 0.0 and result.skipped == 0
    for group in ("seen", "unseen", "all"):
        assert result.groups[group]["Avr"]["f1"] == 1.0
        assert result.groups[group]["Avr"]["rmse"] == 0.0
    noisy = [Predictor.oracle(ENDOVIS, ENDOVIS_SIZE, noise=0.1, seed=s) for s in (3, 3, 4)]
    maps = [next(p.batches(table))[1] for p in noisy]
    clean = next(Predictor.oracle(ENDOVIS, ENDOVIS_SIZE).batches(table))[1]
    np.testing.assert_array_equal(maps[0], maps[1])
    assert not np.array_equal(maps[0], maps[2])
    assert 0.09 < np.std(maps[0] - clean) < 0.11


def test_crop_windows_move_the_parse_back_to_frame_pixels():
    """RMIT's bounding-box crops: the maps cover a window, the parse lands in frame pixels."""
    keypoints = [[300.0, 200.0], [340.0, 200.0], [320.0, 240.0]]  # Tip1, Tip2, Shaft
    records = [_record(THREE, 1, 1, [keypoints])]
    table = pipeline.make_frame_table(records, THREE, (32, 32), scan=False,
                                      crop=pipeline.CropSettings())
    (_, prediction), = Predictor.oracle(THREE, (32, 32)).predictions(table)
    x0, y0, x1, y1 = table.windows[0]
    scale = np.array([(x1 - x0) / 32, (y1 - y0) / 32])
    found = prediction.frames[0].instruments[0]
    # Each joint lands on the centre of the crop pixel holding it: within half a pixel.
    assert (np.abs(found - np.array(keypoints)) <= scale / 2 + 1e-9).all()


# --- from_run_dir ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def rmit_run(tmp_path_factory):
    """A run directory of a 3-joint RMIT DAU-Net-4-3 at 32 x 40 (untrained weights)."""
    directory = str(tmp_path_factory.mktemp("rmit_run"))
    cfg = {"base_features": 4, "depth": 3, "num_outputs": 3}
    model = build_dau_net(**cfg)
    run_dir.save_model_config(directory, cfg)
    tf.train.Checkpoint(model=model).save(os.path.join(directory, run_dir.CHECKPOINT_PREFIX))
    run_dir.write_settings(directory, {"dataset": "rmit", "data": {
        "input_size": [32, 40], "joints": ["Tip1", "Tip2", "Shaft"]}})
    return directory, model


def test_from_run_dir_reads_model_size_joints_and_dataset(rmit_run):
    directory, model = rmit_run
    predictor = Predictor.from_run_dir(directory)
    assert predictor.spec.name == "rmit"
    assert predictor.spec.joint_names == ("Tip1", "Tip2", "Shaft")
    assert predictor.input_size == (32, 40)
    assert predictor.checkpoint == os.path.join(directory, "ckpt-1")
    images = tf.random.stateless_uniform((2, 32, 40, 3), (1, 2), -1.0, 1.0)
    np.testing.assert_array_equal(predictor.maps(images), model(images, training=False).numpy())


def test_from_run_dir_refuses_another_dataset_and_a_size_the_depth_cannot_take(rmit_run):
    directory, _ = rmit_run
    with pytest.raises(ValueError, match="--dataset=endovis but the model .* is for rmit"):
        Predictor.from_run_dir(directory, ENDOVIS)
    with pytest.raises(ValueError, match="input size 30x40 .* not divisible by"):
        Predictor.from_run_dir(directory, input_size=(30, 40))


# --- pseudo-labelling through a predictor ------------------------------------------------------

def test_pseudo_labels_keep_by_the_parsed_instrument_count(tmp_path):
    """The paper rule with an unreachable multi threshold and a zero single one keeps exactly
    the frames parsed as one instrument; the kept file holds the oracle's (rendered) maps."""
    left, right = _endovis_instrument(20), _endovis_instrument(60)
    records = [_record(ENDOVIS, 2, 1, [left, right], "train"),
               _record(ENDOVIS, 2, 2, [left], "train")]
    table = pipeline.make_frame_table(records, ENDOVIS, ENDOVIS_SIZE, scan=False)
    predictor = Predictor.oracle(ENDOVIS, ENDOVIS_SIZE)
    source = sources.DataSource("endovis", None, None, True, "two hand-made frames")
    rule = ConfidenceRule(multi_threshold=1e12, single_threshold=0.0)
    result = write_pseudo_labels(predictor, table, rule, str(tmp_path), source)
    assert [k.frame_index for k in result.kept] == [2] and len(result.tv) == 2
    labels, header = pseudo_labels.read_index(str(tmp_path))
    assert [label.frame_index for label in labels] == [2]
    assert header["map_shape"] == [64, 80, 9] and header["input_size"] == [64, 80]
    settings = header["settings"]
    assert settings["instrument_count"] == "post-processing parse 'paper'"
    assert settings["scaled_thresholds"]["multi"] == pytest.approx(1e12 / 4)
    assert settings["frames_predicted"] == 2 and settings["frames_kept"] == 1
    rendered = next(predictor.batches(table))[2][1]
    stored = pseudo_labels.decode_maps(open(tmp_path / labels[0].file, "rb").read(),
                                       header["map_shape"])
    np.testing.assert_allclose(stored, rendered, atol=1e-3)


# --- the evaluate command and the periodic evaluation agree ------------------------------------

@pytest.mark.slow
def test_evaluate_command_and_periodic_evaluation_give_the_same_metrics(
        tiny_endovis_run, smoke_endovis_root, synthetic_data_dir, run_in_process, tmp_path):
    from ssl_pose.training import settings as S
    from ssl_pose.training.periodic_evaluation import PeriodicEvaluation

    out = tmp_path / "eval"
    run_in_process("evaluate", f"--checkpoint={tiny_endovis_run}", "--profile=smoke",
                   f"--output_dir={out}", "--batch_size=3",
                   env={"SSL_POSE_DATA_DIR": synthetic_data_dir})
    written = json.loads((out / "metrics.json").read_text())
    with open(os.path.join(tiny_endovis_run, run_dir.SETTINGS_FILE)) as f:
        settings = S.from_dict(json.load(f))
    settings = S.resolve(dataclasses.replace(settings, loop=S.LoopSettings(
        iterations=1, eval_every=1, best_split="test")))
    periodic = PeriodicEvaluation(settings, sources.resolve_source(
        "endovis", data_root=smoke_endovis_root), batch_size=5)
    model = run_dir.load_model(tiny_endovis_run)[0]
    values = periodic(model, 0)
    assert len(periodic.records) == written["frames"]
    assert values["map_mse"] == pytest.approx(written["map_mse"], rel=1e-6)
    compared = 0
    for name, value in values.items():
        if name == "map_mse":
            continue
        group, metric = name.split("/")
        expected = written["groups"][group]["Avr"][metric]
        if value != value:
            assert expected != expected, name  # NaN (nothing matched) on both sides
        else:
            assert value == pytest.approx(expected, rel=1e-9), name
        compared += 1
    assert compared == len(periodic.metric_names) - 1 > 0
