"""precision="auto": the dtype policy chosen from the machine's GPU and CPU features."""
import dataclasses

import pytest

from ssl_pose import hardware
from ssl_pose.reproduction.profiles import get_profile
from ssl_pose.training import settings as S

CPUINFO = """processor\t: 0
model name\t: Some CPU
flags\t\t: fpu sse2 avx2 avx512f {extra}
processor\t: 1
flags\t\t: fpu
"""


@pytest.mark.parametrize("extra, native", [("amx_bf16 amx_tile", True), ("avx512_bf16", True),
                                           ("avx512_vnni", False), ("", False)])
def test_native_bfloat16_is_read_from_the_first_cpus_flags(tmp_path, extra, native):
    path = tmp_path / "cpuinfo"
    path.write_text(CPUINFO.format(extra=extra))
    assert hardware.has_native_bfloat16(hardware.cpu_flags(str(path))) is native


def test_unreadable_cpuinfo_means_no_flags(tmp_path):
    assert hardware.cpu_flags(str(tmp_path / "missing")) == set()


@pytest.mark.parametrize("gpu, native, expected", [(True, True, "mixed_float16"),
                                                   (True, False, "mixed_float16"),
                                                   (False, True, "mixed_bfloat16"),
                                                   (False, False, "float32")])
def test_auto_prefers_a_gpu_then_native_bfloat16_then_float32(gpu, native, expected):
    assert hardware.resolve_precision("auto", gpu=gpu, native_bfloat16=native) == expected


@pytest.mark.parametrize("precision", ["float32", "mixed_bfloat16", "mixed_float16"])
def test_a_concrete_precision_is_kept(precision):
    assert hardware.resolve_precision(precision, gpu=True, native_bfloat16=False) == precision


def test_settings_and_profiles_record_the_resolved_policy(monkeypatch):
    monkeypatch.setattr(hardware, "has_gpu", lambda: False)
    monkeypatch.setattr(hardware, "has_native_bfloat16", lambda flags=None: False)
    resolved = S.resolve(dataclasses.replace(S.TrainSettings(), loop=S.LoopSettings(
        precision="auto")))
    assert resolved.loop.precision == "float32"
    quick = get_profile("quick").dataset("endovis")
    assert quick.precision == "auto"
    assert quick.train_flags("DAU-Net-64-3")["precision"] == "float32"
    monkeypatch.setattr(hardware, "has_native_bfloat16", lambda flags=None: True)
    assert quick.train_flags("DAU-Net-64-3")["precision"] == "mixed_bfloat16"


@pytest.mark.parametrize("choice", ["0", "1"])
def test_a_users_onednn_choice_is_kept(choice):
    environ = {"TF_ENABLE_ONEDNN_OPTS": choice}
    hardware.use_onednn_kernels(environ)
    assert environ == {"TF_ENABLE_ONEDNN_OPTS": choice}


@pytest.mark.parametrize("environ, expected", [
    ({}, "1"), ({"TF_ONEDNN_ASSUME_FROZEN_WEIGHTS": "0"}, "0"),
    ({"TF_ONEDNN_ASSUME_FROZEN_WEIGHTS": "1"}, "1")])
def test_frozen_weights_are_assumed_unless_the_user_said_otherwise(environ, expected):
    hardware.assume_frozen_weights(environ)
    assert environ == {"TF_ONEDNN_ASSUME_FROZEN_WEIGHTS": expected}


@pytest.mark.parametrize("value, expected", [("1", True), ("TRUE", True), ("True", True),
                                             ("0", False), ("false", False), ("FALSE", False)])
def test_the_frozen_weight_setting_is_read_as_tensorflow_reads_it(value, expected):
    assert hardware.frozen_weights_assumed({"TF_ONEDNN_ASSUME_FROZEN_WEIGHTS": value}) is expected
    assert hardware.frozen_weights_assumed({}) is None


@pytest.mark.parametrize("value", ["yes", "", " 1", "2"])
def test_a_frozen_weight_value_tensorflow_would_abort_on_is_refused_and_kept(value):
    environ = {"TF_ONEDNN_ASSUME_FROZEN_WEIGHTS": value}
    with pytest.raises(ValueError, match=rf"TF_ONEDNN_ASSUME_FROZEN_WEIGHTS={value!r} .*"
                                         r"expected 1 or true, 0 or false, or the variable unset"):
        hardware.assume_frozen_weights(environ)
    assert environ == {"TF_ONEDNN_ASSUME_FROZEN_WEIGHTS": value}
    with pytest.raises(ValueError, match="not a value TensorFlow reads"):
        hardware.check_weights_can_train(environ)


@pytest.mark.parametrize("environ, refused", [
    ({}, False), ({"TF_ONEDNN_ASSUME_FROZEN_WEIGHTS": "0"}, False),
    ({"TF_ONEDNN_ASSUME_FROZEN_WEIGHTS": "1"}, True),
    ({"TF_ONEDNN_ASSUME_FROZEN_WEIGHTS": "true"}, True)])
def test_training_is_refused_where_convolutions_assume_frozen_weights(environ, refused):
    if not refused:
        hardware.check_weights_can_train(environ)
        return
    with pytest.raises(ValueError, match="training would keep running each convolution with "
                                         "its first weights; unset it"):
        hardware.check_weights_can_train(environ)


FROZEN = {"TF_ONEDNN_ASSUME_FROZEN_WEIGHTS": "1"}


@pytest.mark.slow
def test_an_inference_command_refuses_an_unreadable_frozen_weight_value_before_it_starts(
        run_command, tmp_path):
    proc = run_command("evaluate", f"--checkpoint={tmp_path / 'no-run'}",
                       f"--output_dir={tmp_path / 'out'}", expect_ok=False,
                       env={"TF_ONEDNN_ASSUME_FROZEN_WEIGHTS": "yes"})
    assert proc.returncode == 1
    assert "experiments.evaluate: TF_ONEDNN_ASSUME_FROZEN_WEIGHTS='yes' in the environment is " \
           "not a value TensorFlow reads" in proc.stderr, proc.stderr
    assert list(tmp_path.iterdir()) == []


def test_the_train_command_refuses_frozen_weights_before_it_writes(run_in_process, tmp_path):
    run = tmp_path / "run"
    proc = run_in_process("train", f"--model_dir={run}", "--profile=smoke", env=FROZEN,
                          expect_ok=False)
    assert proc.returncode == 1 and "experiments.train: TF_ONEDNN_ASSUME_FROZEN_WEIGHTS='1'" \
        in proc.stderr, proc.stderr
    assert not run.exists()


def test_the_training_loop_refuses_frozen_weights_before_it_writes(monkeypatch, tmp_path):
    from ssl_pose.training import loop

    monkeypatch.setenv("TF_ONEDNN_ASSUME_FROZEN_WEIGHTS", "1")
    settings = S.resolve(S.TrainSettings())
    with pytest.raises(ValueError, match="first weights"):
        loop.train(settings, lambda start: None, str(tmp_path / "run"))
    with pytest.raises(ValueError, match="first weights"):
        loop.Trainer(settings, str(tmp_path / "run"), None, True, {}, None)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("command", ["tables", "figures"])
def test_the_table_and_figure_commands_refuse_frozen_weights_before_any_run(
        command, run_in_process, tmp_path):
    proc = run_in_process(command, f"--results_dir={tmp_path / 'results'}", "--profile=smoke",
                          *(["--table=4"] if command == "tables" else []), env=FROZEN,
                          expect_ok=False)
    assert proc.returncode == 1 and f"experiments.{command}: TF_ONEDNN_ASSUME_FROZEN_WEIGHTS" \
        in proc.stderr, proc.stderr
    assert list(tmp_path.iterdir()) == []


def test_a_runner_checks_the_environment_its_commands_get(tmp_path):
    from ssl_pose.reproduction import runs

    data = runs.DataConfig(get_profile("smoke"))
    with pytest.raises(ValueError, match="first weights"):
        runs.Runner(str(tmp_path), data, env=dict(FROZEN))
    runs.Runner(str(tmp_path), data, env={})


@pytest.mark.parametrize("what", ["--what=vat", "--what=model"])
def test_the_benchmark_refuses_frozen_weights_before_its_training_figures(what, run_in_process):
    # Its own frozen-weight child (--model_inference_only) times no training step: the model
    # figures' test runs it.
    proc = run_in_process("benchmark", what, env=FROZEN, expect_ok=False)
    assert proc.returncode == 1 and proc.stdout == ""  # nothing was timed
    assert "experiments.benchmark: TF_ONEDNN_ASSUME_FROZEN_WEIGHTS='1'" in proc.stderr


@pytest.mark.slow
@pytest.mark.parametrize("command, flags", [
    ("evaluate", ["--output_dir={out}", "--profile=smoke"]),
    ("pseudo_label", ["--output={out}", "--profile=smoke", "--multi_threshold=0",
                      "--single_threshold=0"])])
def test_the_inference_commands_hand_batch_1_convolutions_reordered_filters(
        command, flags, tiny_endovis_run, synthetic_data_dir, tmp_path, run_command,
        batch1_filter_layouts):
    # experiments.predict's test also shows that the poses stay the same.
    out = tmp_path / "out"
    proc = run_command(command, f"--checkpoint={tiny_endovis_run}", "--batch_size=1",
                       *(flag.format(out=out) for flag in flags),
                       env={"SSL_POSE_DATA_DIR": synthetic_data_dir, "ONEDNN_VERBOSE": "1",
                            hardware.FROZEN_WEIGHTS_ENV: None})
    layouts = batch1_filter_layouts(proc.stdout)
    assert layouts and "cdba" not in layouts


@pytest.mark.parametrize("dilation, gpu, onednn, refused", [
    (2, False, False, True), (1, False, False, False), (2, True, False, False),
    (2, False, True, False)])
def test_a_dilated_network_trains_on_a_cpu_with_onednn_kernels_only(dilation, gpu, onednn,
                                                                   refused):
    if not refused:
        hardware.check_dilation_can_train(dilation, gpu=gpu, onednn=onednn)
        return
    with pytest.raises(ValueError, match=r"dilation=2: on a CPU, TensorFlow computes a dilated "
                                         r"convolution's gradient with its oneDNN kernels only"):
        hardware.check_dilation_can_train(dilation, gpu=gpu, onednn=onednn)


@pytest.mark.slow
def test_the_train_command_refuses_a_dilated_network_without_onednn_before_it_writes(
        run_command, tmp_path):
    """Without oneDNN, TensorFlow's CPU Conv2DBackpropInput refuses dilation 2 ("Current CPU
    implementations do not yet support dilation rates larger than 1") at the first step."""
    run = tmp_path / "run"
    proc = run_command("train", f"--model_dir={run}", "--profile=smoke", "--dilation=2",
                       env={"TF_ENABLE_ONEDNN_OPTS": "0"}, expect_ok=False)
    assert proc.returncode == 1
    assert "experiments.train: dilation=2: on a CPU" in proc.stderr, proc.stderr
    assert "TF_ENABLE_ONEDNN_OPTS='0'" in proc.stderr
    assert not run.exists()


def test_onednn_asked_for_after_tensorflow_loaded_is_set_with_a_warning_that_it_is_late():
    import tensorflow  # noqa: F401

    environ = {}
    with pytest.warns(UserWarning, match="imported before ssl_pose.*import ssl_pose first"):
        hardware.use_onednn_kernels(environ)
    assert environ == {"TF_ENABLE_ONEDNN_OPTS": "1"}


ONEDNN_PROBE = ("import os, ssl_pose.hardware as h; "
                "print(os.environ['TF_ENABLE_ONEDNN_OPTS'], h.onednn_kernels_on())")


@pytest.mark.slow
@pytest.mark.parametrize("preset, expected", [(None, "1 True"), ("0", "0 False")])
def test_importing_ssl_pose_gives_tensorflow_its_onednn_kernels(run_script, preset, expected):
    proc = run_script(ONEDNN_PROBE, env={"TF_ENABLE_ONEDNN_OPTS": preset})
    assert proc.stdout.split()[-2:] == expected.split()
