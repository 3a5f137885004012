"""experiments.benchmark: the model figures' timing protocol and the FLOP rates it derives, the
VAT step figures, and its flags' ranges."""
import numpy as np
import pytest

from experiments import benchmark


def test_time_calls_times_repeats_calls_after_a_first_and_an_untimed_one():
    calls = []
    figures = benchmark._time_calls(lambda: calls.append(1), repeats=4)
    assert len(calls) == 1 + 1 + 4
    assert set(figures) == {"first_s", "median_s", "min_s"}
    assert 0 <= figures["min_s"] <= figures["median_s"]


@pytest.mark.slow
def test_model_figures_derive_gflop_rates_from_the_median_times(capsys):
    height, width = 32, 40
    results = benchmark.bench_model(repeats=1, seed=0, base_features=4, depth=3, height=height,
                                    width=width, precisions=("float32",))
    forward = results["model"]["gflop_per_frame"]
    # A 3x3 convolution 64 -> 64 with bias: 2 FLOP per multiply-add plus one per bias add.
    conv_gflop = (2 * height * width * 64 * 64 * 9 + height * width * 64) / 1e9
    gflop_per_call = {"conv 3x3 64->64 b1": conv_gflop, "inference b1": forward,
                      "inference b8": 8 * forward, "training step b5": 3 * 5 * forward}
    conv = results["float32 conv 3x3 64->64 b1"]
    for name, gflop in gflop_per_call.items():
        figures = results[f"float32 {name}"]
        assert figures["gflop_s"] == pytest.approx(gflop / figures["median_s"])
        assert figures["ratio_to_conv"] == pytest.approx(figures["gflop_s"] / conv["gflop_s"])
        assert figures["first_s"] > 0 and figures["min_s"] <= figures["median_s"]
    # Timed again in a child process with frozen weights, against the child's convolution.
    frozen_conv = results["float32 frozen conv 3x3 64->64 b1"]
    for name in ("conv 3x3 64->64 b1", "inference b1", "inference b8"):
        figures = results[f"float32 frozen {name}"]
        assert figures["gflop_s"] == pytest.approx(gflop_per_call[name] / figures["median_s"])
        assert figures["ratio_to_conv"] == pytest.approx(figures["gflop_s"]
                                                         / frozen_conv["gflop_s"])
    assert "float32 frozen training step b5" not in results
    assert results["model"]["peak_rss_mb"] > 0
    printed = capsys.readouterr().out
    assert "DAU-Net-4-3 at 32 x 40" in printed and "float32        training step b5" in printed
    assert "TF_ONEDNN_ASSUME_FROZEN_WEIGHTS=1" in printed
    assert "float32 frozen inference b1" in printed
    # The test process imported ssl_pose first, as the commands do.
    assert "TensorFlow's oneDNN kernels on" in printed


def test_vat_figures_time_each_methods_step_and_give_the_ratio_of_their_medians(monkeypatch,
                                                                                capsys):
    """The protocol, with stand-in trainers: a real VAT step's graph costs half a minute to
    trace, and the loop's VAT step is tested in test_training_methods.py."""
    from ssl_pose.training import settings as S

    requested, calls, images = [], [], {}

    class Trainer:
        def __init__(self, method):
            self.method = method

        def train_step(self, batch):
            calls.append((self.method, tuple(batch["image"].shape),
                          tuple(batch["targets"].shape)))
            images.setdefault(self.method, batch["image"].numpy())

    def trainer(method, precision, base_features, depth, height, width, seed, run_dir):
        requested.append((method, precision, base_features, depth, height, width))
        settings = S.resolve(S.TrainSettings(method=method,
                                             data=S.DataSettings(input_size=(height, width))))
        return settings, Trainer(method)

    monkeypatch.setattr(benchmark, "_trainer", trainer)
    results = benchmark.bench_vat(repeats=3, seed=0, base_features=4, depth=2, height=16,
                                  width=20)
    assert requested == [("vat", "float32", 4, 2, 16, 20), ("supervised", "float32", 4, 2, 16, 20)]
    # each: a first call, an untimed one, then the timed ones, on one batch of 5 EndoVis frames
    assert calls == ([("vat", (5, 16, 20, 3), (5, 16, 20, 9))] * 5
                     + [("supervised", (5, 16, 20, 3), (5, 16, 20, 9))] * 5)
    np.testing.assert_array_equal(images["vat"], images["supervised"])  # the same batch
    vat, supervised = results["vat step b5"], results["supervised step b5"]
    for figures in (vat, supervised):
        assert set(figures) == {"first_s", "median_s", "min_s"}
        assert 0 < figures["min_s"] <= figures["median_s"]
    assert results["vat"]["median_ratio"] == pytest.approx(
        vat["median_s"] / supervised["median_s"])
    printed = capsys.readouterr().out
    assert "vat: DAU-Net-4-2 at 16 x 20, float32, batch 5, 3 timed calls" in printed
    assert "  vat        step b5" in printed and "  supervised step b5" in printed
    assert f"a VAT step costs {results['vat']['median_ratio']:.2f} supervised steps" in printed


@pytest.mark.parametrize("flag", ["--repeats=0", "--model_repeats=0", "--model_depth=1",
                                  "--model_width=-8"])
def test_counts_and_sizes_out_of_range_are_refused_before_any_benchmark(flag, run_in_process):
    proc = run_in_process("benchmark", flag, expect_ok=False)
    assert proc.returncode == 1 and f"flag {flag}" in proc.stderr, proc.stderr
    assert proc.stdout == ""  # nothing was timed


@pytest.mark.parametrize("value", ["float64", ""])
def test_an_unknown_or_empty_precision_list_is_refused_before_any_benchmark(value,
                                                                             run_in_process):
    proc = run_in_process("benchmark", f"--model_precisions={value}", expect_ok=False)
    assert proc.returncode == 1 and proc.stdout == ""
    assert "flag --model_precisions=" in proc.stderr
    assert "expected one or more of float32,mixed_bfloat16" in proc.stderr


def test_the_predict_benchmark_needs_a_checkpoint_and_an_input(run_in_process):
    proc = run_in_process("benchmark", "--what=predict", "--predict_input=clip.mp4",
                          expect_ok=False)
    assert proc.returncode == 1 and proc.stdout == ""
    assert "--what=predict needs --predict_checkpoint and --predict_input" in proc.stderr
