"""SavedModel export and checkpoint conversion (library functions and command lines)."""
import json
import os
import re

import numpy as np
import pytest
import tensorflow as tf

from absl import app, flags

from experiments import convert_checkpoint
from experiments import export as export_command
from experiments.convert_checkpoint import convert, dataset_of_outputs
from experiments.export import EXPORT_CONFIG, export
from ssl_pose import config
from ssl_pose.confidence import total_variation_np
from ssl_pose.data.images import network_input
from ssl_pose.model import build_dau_net
from ssl_pose.predictor import Predictor
from ssl_pose.run_dir import load_model, save_model_config
from original_tf1 import original_arrays, save_tf1
from test_original_checkpoint import BASE, DEPTH, OUTPUTS, _images

CONFIG = dict(base_features=4, depth=2, num_outputs=9, dropout=0.1)


def _model_dir(path):
    save_model_config(str(path), CONFIG)
    model = build_dau_net(**CONFIG)
    prefix = tf.train.Checkpoint(model=model).save(os.path.join(str(path), "ckpt"))
    return model, prefix


def _parse(command, *args):
    """Fresh flags of ``command`` parsed from ``args``."""
    flag_values = flags.FlagValues()
    command.define_flags(flag_values)
    flag_values(["prog", *args])
    return flag_values


@pytest.mark.slow
def test_saved_model_serves_raw_frames_of_any_size(tmp_path):
    model, prefix = _model_dir(tmp_path / "model")
    out = str(tmp_path / "saved")
    export(prefix, out, input_size=(16, 24))
    serve = tf.saved_model.load(out).signatures["serving_default"]
    frame = np.random.default_rng(3).integers(0, 256, (20, 30, 3)).astype(np.uint8)

    single = serve(frames=tf.constant(frame))
    # The predict command's path: resize, round to 8 bits, normalise, then the Keras model.
    expected = model(network_input(frame[np.newaxis], (16, 24)), training=False).numpy()
    unrounded = tf.image.resize(frame[np.newaxis].astype(np.float32), (16, 24), "bilinear")
    # Skipping the rounding changes these maps by far more than the tolerance below.
    assert np.abs(model(unrounded / 127.5 - 1.0, training=False) - expected).max() > 1e-3
    assert single["maps"].dtype == tf.float32 and single["maps"].shape == (1, 16, 24, 9)
    np.testing.assert_allclose(single["maps"], expected, atol=1e-5)
    np.testing.assert_allclose(single["total_variation"], total_variation_np(expected),
                               rtol=1e-5)

    batch = serve(frames=tf.constant(np.stack([frame, frame[::-1]])))
    assert batch["maps"].shape == (2, 16, 24, 9) and batch["total_variation"].shape == (2,)
    np.testing.assert_allclose(batch["maps"][0], expected[0], atol=1e-5)

    with open(os.path.join(out, "saved_model.pb"), "rb") as f:
        assert b"PyFunc" not in f.read()
    with open(os.path.join(out, EXPORT_CONFIG)) as f:
        metadata = json.load(f)
    assert metadata["input_size"] == [16, 24] and metadata["channels"][5] == "LeftClasper-Head"
    with pytest.raises(tf.errors.InvalidArgumentError, match=r"\[H, W, 3\] or \[B, H, W, 3\]"):
        serve(frames=tf.zeros((20, 30, 4), tf.uint8))


def test_export_rejects_bad_arguments_before_work(tmp_path):
    _, prefix = _model_dir(tmp_path / "model")
    with pytest.raises(ValueError, match=r"15x24 \(height x width\) is not divisible by 2"):
        export(prefix, str(tmp_path / "a"), input_size=(15, 24))
    with pytest.raises(ValueError, match=r"checkpoint '.*ckpt-9' does not exist"):
        export(str(tmp_path / "model" / "ckpt-9"), str(tmp_path / "b"))
    with pytest.raises(ValueError, match=r"exists and is not empty"):
        export(prefix, str(tmp_path / "model"))
    with pytest.raises(ValueError, match=r"unknown dataset 'kitti'"):
        export(prefix, str(tmp_path / "c"), dataset="kitti")
    assert not os.path.exists(tmp_path / "a")
    parsed = _parse(export_command, f"--checkpoint={prefix}", f"--output={tmp_path / 'd'}",
                    "--input_height=30", "--input_width=41")
    with pytest.raises(app.UsageError, match=r"30x41 \(height x width\) is not divisible by 2"):
        export_command.run(parsed)
    parsed = _parse(export_command, f"--checkpoint={prefix}", f"--output={tmp_path / 'd'}",
                    "--input_height=32")
    with pytest.raises(app.UsageError, match=r"both --input_height and --input_width"):
        export_command.run(parsed)
    with pytest.raises(flags.IllegalFlagValueError, match="input_width"):
        _parse(export_command, "--checkpoint=x", "--output=y", "--input_width=0")


def test_a_truncated_model_config_is_one_line_naming_it(tmp_path, run_in_process):
    _model_dir(tmp_path / "model")
    config_file = tmp_path / "model" / "model_config.json"
    config_file.write_text(config_file.read_text()[:30])
    proc = run_in_process("export", f"--checkpoint={tmp_path / 'model'}",
                          f"--output={tmp_path / 'saved'}", expect_ok=False)
    assert proc.returncode == 1
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith(f"experiments.export: {config_file} is not valid JSON"), line
    assert not (tmp_path / "saved").exists()


@pytest.mark.slow
def test_convert_checkpoint_command_writes_a_model_directory(tmp_path):
    original = str(tmp_path / "original" / "model.ckpt-50000")
    expected = save_tf1(original, original_arrays(BASE, DEPTH, OUTPUTS), _images())
    out = tmp_path / "converted"
    convert_checkpoint.run(_parse(convert_checkpoint, f"--original={original}", f"--output={out}"))
    with open(out / "model_config.json") as f:
        assert json.load(f) == {"activation": "rlrelu", "base_features": 8, "depth": 3,
                                "dropout": 0.1, "num_outputs": 9}
    with open(out / "conversion.json") as f:
        conversion = json.load(f)
    assert len(conversion["loaded"]) == 58 and len(conversion["ignored"]["optimizer"]) == 5
    assert conversion["dataset"] == config.ENDOVIS
    model, _ = load_model(str(out))
    np.testing.assert_allclose(model(_images(), training=False), expected, atol=1e-4, rtol=1e-4)


def test_convert_checkpoint_errors(tmp_path):
    parsed = _parse(convert_checkpoint, f"--original={tmp_path / 'missing'}",
                    f"--output={tmp_path / 'out'}")
    with pytest.raises(app.UsageError, match=r"checkpoint '.*missing' does not exist"):
        convert_checkpoint.run(parsed)
    with pytest.raises(flags.IllegalFlagValueError, match="depth"):
        _parse(convert_checkpoint, "--original=x", "--output=y", "--depth=1")
    original = str(tmp_path / "model.ckpt")
    save_tf1(original, original_arrays(BASE, DEPTH, OUTPUTS))
    with pytest.raises(ValueError, match=r"tensors with a different shape"):
        convert(original, str(tmp_path / "out"), base_features=16)
    assert not os.path.exists(tmp_path / "out" / "model_config.json")
    convert(original, str(tmp_path / "out"))
    written = _listing(tmp_path / "out")
    with pytest.raises(ValueError, match=r"already holds a model converted before "
                       r"\(conversion\.json\); a conversion never replaces one"):
        convert(original, str(tmp_path / "out"))
    assert _listing(tmp_path / "out") == written


def _listing(folder):
    """{name: bytes} of every file in ``folder``."""
    return {name: (folder / name).read_bytes() for name in sorted(os.listdir(folder))}


def test_convert_checkpoint_writes_only_into_a_new_or_empty_folder(tmp_path, run_in_process):
    original_dir = tmp_path / "original"
    save_tf1(str(original_dir / "model.ckpt-50000"), original_arrays(4, 2, OUTPUTS))
    before = _listing(original_dir)
    with pytest.raises(ValueError, match=r"--output '.*original' exists and is not empty, and "
                       r"is not a folder this command wrote \(no conversion\.json\).*README"):
        convert(str(original_dir), str(original_dir))
    assert _listing(original_dir) == before  # its TF1 'checkpoint' state file untouched

    (tmp_path / "empty").mkdir()
    convert(str(original_dir), str(tmp_path / "empty"))
    assert os.path.isfile(tmp_path / "empty" / "conversion.json")

    (tmp_path / "notes.txt").write_text("mine")
    for output, where in [(tmp_path / "notes.txt" / "model", "lies under '.*notes.txt', a file"),
                          (tmp_path / "notes.txt", "is a file")]:
        proc = run_in_process("convert_checkpoint", f"--original={original_dir}",
                              f"--output={output}", expect_ok=False)
        assert proc.returncode == 1
        (line,) = proc.stderr.strip().splitlines()
        assert re.fullmatch(f"experiments.convert_checkpoint: --output '{re.escape(str(output))}' "
                            f"{where}, not a folder: expected a new or empty directory "
                            r"\(see README.md\)", line), line
    assert (tmp_path / "notes.txt").read_text() == "mine"


@pytest.mark.slow
def test_a_four_map_checkpoint_converts_to_an_rmit_model_predict_and_export_use(tmp_path):
    original = str(tmp_path / "original" / "model.ckpt-50000")
    save_tf1(original, original_arrays(4, 2, config.RMIT_SPEC.num_maps))
    refused = _parse(convert_checkpoint, f"--original={original}", f"--output={tmp_path / 'a'}",
                     "--dataset=endovis")
    with pytest.raises(app.UsageError, match=r"^--dataset=endovis but '.*model\.ckpt-50000' has "
                       r"4 output maps, rmit's number \(endovis 9, rmit 4\): omit --dataset or "
                       r"give rmit \(see README.md\)$"):
        convert_checkpoint.run(refused)
    assert not os.path.exists(tmp_path / "a")

    out = tmp_path / "converted"
    convert_checkpoint.run(_parse(convert_checkpoint, f"--original={original}", f"--output={out}"))
    with open(out / "model_config.json") as f:
        assert json.load(f) == {"activation": "rlrelu", "base_features": 4, "depth": 2,
                                "dropout": config.RMIT_SPEC.dropout, "num_outputs": 4}
    with open(out / "conversion.json") as f:
        assert json.load(f)["dataset"] == config.RMIT
    predictor = Predictor.from_run_dir(str(out))  # as predict and evaluate load --checkpoint
    assert (predictor.spec.name, predictor.input_size) == (config.RMIT, (288, 384))
    assert predictor.channels == [0, 1, 2, 3]
    written = export(str(out), str(tmp_path / "saved"))
    assert (written["dataset"], written["input_size"]) == (config.RMIT, [288, 384])
    assert written["channels"] == list(config.RMIT_SPEC.joint_names)


def test_the_dataset_of_a_conversion_follows_the_number_of_output_maps():
    assert dataset_of_outputs(9, None, "ckpt") == config.ENDOVIS
    assert dataset_of_outputs(4, None, "ckpt") == config.RMIT
    assert dataset_of_outputs(4, config.RMIT, "ckpt") == config.RMIT
    with pytest.raises(ValueError, match=r"^--dataset=rmit but 'ckpt' has 9 output maps, "
                       r"endovis's number"):
        dataset_of_outputs(9, config.RMIT, "ckpt")
    # Three maps (RMIT's tips and shaft, Tables 2 and 10) are no dataset's whole output.
    with pytest.raises(ValueError, match=r"^'ckpt' has 3 output maps, no dataset's number "
                       r"\(endovis 9, rmit 4\): give --dataset"):
        dataset_of_outputs(3, None, "ckpt")
    assert dataset_of_outputs(3, config.RMIT, "ckpt") == config.RMIT
