"""Run directories: where their files are, what commands read from them, and atomic JSON."""
import json
import os

import numpy as np
import pytest
import tensorflow as tf

from experiments.export import EXPORT_CONFIG, export
from ssl_pose import config
from ssl_pose.data.images import network_input
from ssl_pose.jsonfile import read_json, write_json
from ssl_pose.model import build_dau_net
from ssl_pose.run_dir import (AVERAGED_DIR, BEST_DIR, CONVERSION_FILE, SETTINGS_FILE,
                              load_model_config, model_depth, recorded_run, run_dataset,
                              run_dir_of, save_model_config, write_settings)
from ssl_pose.training import settings as S
from ssl_pose.training.loop import model_config

RUN_SIZE = (48, 64)  # RMIT trained at a sixth of its paper size, 288 x 384


def _run_directory(path, dataset=config.RMIT, input_size=RUN_SIZE, joints=None):
    """A run directory as training writes it (settings.json, model_config.json, a checkpoint,
    averaged/), with untrained weights; returns (model, run directory)."""
    settings = S.resolve(S.TrainSettings(
        dataset=dataset, model=S.ModelSettings(base_features=4, depth=2),
        data=S.DataSettings(input_size=input_size, joints=joints)))
    cfg = model_config(settings)
    model = build_dau_net(**cfg)
    os.makedirs(path)
    write_settings(str(path), settings.to_dict())
    for folder in (str(path), os.path.join(str(path), AVERAGED_DIR)):
        save_model_config(folder, cfg)
        tf.train.Checkpoint(model=model).save(os.path.join(folder, "ckpt"))
    return model, str(path)


def test_run_dir_of_finds_the_settings_of_best_and_averaged(tmp_path):
    _, run = _run_directory(tmp_path / "run")
    os.makedirs(tmp_path / "run" / BEST_DIR)
    assert run_dir_of(run) == run
    assert run_dir_of(os.path.join(run, "ckpt-1")) == run
    assert run_dir_of(os.path.join(run, AVERAGED_DIR)) == run
    assert run_dir_of(os.path.join(run, AVERAGED_DIR, "ckpt-1")) == run
    assert run_dir_of(os.path.join(run, BEST_DIR)) == run
    os.makedirs(tmp_path / "converted")
    assert run_dir_of(str(tmp_path / "converted")) is None
    # Only best/ and averaged/ inherit their parent's settings.
    os.makedirs(tmp_path / "run" / "other")
    assert run_dir_of(os.path.join(run, "other")) is None


def test_recorded_run_reads_dataset_size_and_joints(tmp_path):
    _, run = _run_directory(tmp_path / "run", joints=("Tip1", "Tip2", "Shaft"))
    recorded = recorded_run(os.path.join(run, AVERAGED_DIR))
    assert (recorded.directory, recorded.dataset, recorded.input_size, recorded.joints) == (
        run, config.RMIT, RUN_SIZE, ("Tip1", "Tip2", "Shaft"))
    assert recorded_run(str(tmp_path)) is None
    with open(os.path.join(run, SETTINGS_FILE), "w") as f:
        f.write('{"dataset": "rmit", "data": {}}')
    with pytest.raises(ValueError, match=r"settings\.json is unreadable or lacks the dataset"):
        recorded_run(run)


def test_run_dataset_agrees_with_the_run_or_refuses(tmp_path):
    _, run = _run_directory(tmp_path / "run")
    assert run_dataset(run, None, config.ENDOVIS) == config.RMIT
    assert run_dataset(run, config.RMIT, config.ENDOVIS) == config.RMIT
    with pytest.raises(ValueError, match=r"--dataset=endovis but the model of .* is for rmit"):
        run_dataset(run, config.ENDOVIS, config.ENDOVIS)
    converted = tmp_path / "converted"
    os.makedirs(converted)
    assert run_dataset(str(converted), None, config.ENDOVIS) == config.ENDOVIS
    assert run_dataset(str(converted), config.RMIT, config.ENDOVIS) == config.RMIT
    write_json(str(converted / CONVERSION_FILE), {"dataset": config.RMIT})
    assert run_dataset(str(converted), None, config.ENDOVIS) == config.RMIT
    with pytest.raises(ValueError, match=r"conversion\.json"):
        run_dataset(str(converted), config.ENDOVIS, config.ENDOVIS)


def test_model_depth_reads_the_config_or_the_builder_default(tmp_path):
    _, run = _run_directory(tmp_path / "run")
    assert model_depth(os.path.join(run, AVERAGED_DIR, "ckpt-1")) == 2
    save_model_config(str(tmp_path / "no_depth"), {"base_features": 4, "num_outputs": 9})
    assert model_depth(str(tmp_path / "no_depth")) == 3  # build_dau_net's default
    with pytest.raises(ValueError, match=r"no model_config\.json in"):
        model_depth(str(tmp_path))


@pytest.mark.parametrize("content", [b'{"base_features": 4, "dep', b"", b"\xff\xfe\x00garbage"])
def test_an_unreadable_model_config_is_one_error_naming_the_file(tmp_path, content):
    (tmp_path / "model_config.json").write_bytes(content)
    with pytest.raises(ValueError) as caught:
        load_model_config(str(tmp_path))
    assert str(caught.value).startswith(f"{tmp_path / 'model_config.json'} is not valid JSON (")


def test_write_json_replaces_whole_files_only(tmp_path):
    path = str(tmp_path / "doc.json")
    write_json(path, {"b": 1, "a": float("nan")}, sort_keys=True)
    with open(path) as f:
        text = f.read()
    assert text == '{\n  "a": NaN,\n  "b": 1\n}\n'
    with pytest.raises(TypeError):
        write_json(path, {"a": object()})
    assert read_json(path)["b"] == 1  # the earlier file is intact
    assert os.listdir(tmp_path) == ["doc.json"]  # no temporary file left
    assert read_json(str(tmp_path / "missing.json")) is None


@pytest.mark.slow
def test_export_of_a_run_uses_its_dataset_and_trained_size(tmp_path):
    model, run = _run_directory(tmp_path / "run")
    written = export(os.path.join(run, AVERAGED_DIR), str(tmp_path / "saved"))
    assert written["input_size"] == list(RUN_SIZE) and written["dataset"] == config.RMIT
    assert written["channels"][:4] == list(config.RMIT_SPEC.joint_names)
    assert written["input_size_source"] == f"trained size ({run})"
    with open(tmp_path / "saved" / EXPORT_CONFIG) as f:
        assert json.load(f) == written
    serve = tf.saved_model.load(str(tmp_path / "saved")).signatures["serving_default"]
    frame = np.random.default_rng(0).integers(0, 256, (72, 96, 3)).astype(np.uint8)
    maps = serve(frames=tf.constant(frame))["maps"]
    expected = model(network_input(frame[None], RUN_SIZE), training=False)
    assert maps.shape == (1,) + RUN_SIZE + (config.RMIT_SPEC.num_maps,)
    np.testing.assert_allclose(maps, expected, atol=1e-5)
    with pytest.raises(ValueError, match=r"--dataset=endovis but the model of .* is for rmit"):
        export(run, str(tmp_path / "other"), dataset=config.ENDOVIS)
    assert not os.path.exists(tmp_path / "other")


@pytest.mark.slow
def test_exported_run_gives_evaluate_s_total_variation(tmp_path, synthetic_data_dir,
                                                        run_in_process):
    """The same frames through ``export``'s SavedModel and through ``evaluate`` (which takes
    the size from the run) give the same per-frame TV; at RMIT's paper size it would be about
    six times larger (TV grows with the image side)."""
    _, run = _run_directory(tmp_path / "run")
    export(run, str(tmp_path / "saved"))
    predictions = tmp_path / "predictions.json"
    env = {"SSL_POSE_DATA_DIR": synthetic_data_dir}
    args = [f"--checkpoint={run}/{AVERAGED_DIR}", "--profile=smoke",
            f"--output_dir={tmp_path / 'eval'}"]
    refused = run_in_process("evaluate", *args, "--dataset=endovis", env=env, expect_ok=False)
    assert refused.returncode == 1
    assert ("--dataset=endovis but the model of" in refused.stderr
            and "is for rmit" in refused.stderr)
    assert not os.path.exists(tmp_path / "eval")
    proc = run_in_process("evaluate", *args, f"--predictions={predictions}", env=env)
    assert "rmit test" in proc.stdout
    frames = read_json(str(predictions))["frames"]
    assert len(frames) >= 4
    serve = tf.saved_model.load(str(tmp_path / "saved")).signatures["serving_default"]
    import cv2

    for frame in frames[:4]:
        rgb = cv2.imread(frame["image_path"], cv2.IMREAD_COLOR)[..., ::-1].copy()
        tv = float(serve(frames=tf.constant(rgb))["total_variation"][0])
        # Both round the resized frame to 8 bits, as training does.
        assert tv == pytest.approx(frame["tv"], rel=1e-4)
