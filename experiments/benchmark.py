"""Speed benchmarks of the pipeline's stages, on this machine's CPU.

  python -m experiments.benchmark [--what=all|postprocess[,...]] [--repeats=200] [--seed=0]

Each benchmark is one named function of BENCHMARKS; --what picks some by name (comma
separated, default all). Each prints its figures (median and 90th percentile wall time per
call, milliseconds) and returns them as a dict.

postprocess: maps -> instruments for one frame, on realistic stand-ins of network output:
  * multi-instrument (EndoVis, 256 x 320 x 9): rendered targets of two instruments
    (``ssl_pose.data.targets.render_targets``) plus Gaussian noise, parsed with the TV gate
    inside the uncertain band (the slowest path: the connection maps are high-boosted) and
    without TV gating;
  * single-instrument (RMIT, 288 x 384 x 4): rendered targets of one instrument plus noise.
  The target of the paper's post-processing speed here is a median of 5 ms per EndoVis frame
  (Du et al. report 89 ms of post-processing).

pipeline: images per second of the labelled EndoVis training stream (see ``bench_pipeline``).

predict: end-to-end frames per second of ``experiments.predict``'s pipeline (decoding, resizing,
  batched inference, parsing; ``ssl_pose.video_prediction``) on --predict_input with the model
  of --predict_checkpoint, writing no files: a first pass (tracing included) and a second one.
  It runs only when both flags are given (``all`` leaves it out otherwise).

model: DAU-Net (default DAU-Net-64-3, 9 outputs, at 256 x 320) in float32 and mixed_bfloat16
  (--model_precisions picks some):
  inference at batch 1 and 8, and one step of the training loop's supervised Trainer at batch 5
  (slope draw, forward with dropout, MSE, backward, Adam), each with its first call (tracing
  included), median and least time; the forward GFLOP per frame (``ssl_pose.model.flops``),
  the GFLOP/s each figure implies, and its ratio to the GFLOP/s of a single 3 x 3 convolution
  (64 -> 64 channels, same size and precision) timed in the same run, the rate this CPU
  attains; the process's peak resident memory; and whether TensorFlow's oneDNN kernels are
  on (``ssl_pose.hardware``). Then the convolution and inference figures again, timed in a
  child process with frozen weights (``hardware.assume_frozen_weights``), as
  ``experiments.predict``, ``evaluate`` and ``pseudo_label`` run the network; their ratios are
  to the child's own convolution. Only ratios within one process compare well on a shared host.

vat: one step of the training loop's VAT Trainer (exact power method, one power iteration, as
  Tables 7 and 8 train it) and one of its supervised Trainer, float32 at batch 5 on the same
  batch, at the size the model_* flags give; first-call, median and least time of each, and
  the ratio of the medians (the cost of one VAT step in supervised steps).
"""
from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np
from absl import app, flags

from ssl_pose import cli, hardware

FLAGS = flags.FLAGS

# Two EndoVis instruments entering from either side, (x, y) original-frame pixels.
ENDOVIS_INSTRUMENTS = np.array([
    [[330, 300], [335, 270], [250, 250], [160, 230], [10, 200]],
    [[420, 310], [400, 335], [480, 380], [560, 420], [710, 470]]], np.float32)
# One RMIT instrument (tip1, tip2, shaft, end), original-frame pixels.
RMIT_INSTRUMENT = np.array([[[300, 200], [320, 215], [360, 260], [520, 420]]], np.float32)
NOISE_STD = 0.01
NOISE_SIGMA_PX = 4.0


def define_flags():
    """Defines the flags (only when run as a program)."""
    flags.DEFINE_list("what", ["all"], f"Benchmarks to run: all or some of {sorted(BENCHMARKS)}.")
    flags.DEFINE_integer("repeats", 200, "Timed calls per measurement.", lower_bound=1)
    flags.DEFINE_integer("seed", 0, "Seed of the noise added to the rendered maps.")
    flags.DEFINE_integer("model_repeats", 5, "model, vat: timed calls per figure.", lower_bound=1)
    flags.DEFINE_integer("model_base_features", 64, "model, vat: DAU-Net base features.",
                         lower_bound=1)
    flags.DEFINE_integer("model_depth", 3, "model, vat: DAU-Net resolution levels.", lower_bound=2)
    flags.DEFINE_integer("model_height", 256, "model, vat: input height.", lower_bound=1)
    flags.DEFINE_integer("model_width", 320, "model, vat: input width.", lower_bound=1)
    flags.DEFINE_list("model_precisions", list(MODEL_PRECISIONS),
                      f"model: the precisions timed, some of {list(MODEL_PRECISIONS)} (on a CPU "
                      "without native bfloat16, mixed_bfloat16 times TensorFlow's emulation).")
    flags.register_validator(
        "model_precisions", lambda names: bool(names) and set(names) <= set(MODEL_PRECISIONS),
        f"expected one or more of {','.join(MODEL_PRECISIONS)}")
    flags.DEFINE_bool("model_inference_only", False,
                      "model: time the convolution and inference only, with no frozen-weight "
                      "child (the child's own mode).")
    flags.DEFINE_string("predict_checkpoint", None, "predict: a run or model directory.")
    flags.DEFINE_string("predict_input", None, "predict: a video, frame folder or glob.")
    flags.DEFINE_integer("predict_batch_size", 8, "predict: frames per batch.", lower_bound=1)


def _noisy_targets(keypoints_frame_px, spec, rng) -> np.ndarray:
    """Rendered target maps at the spec's input size plus smooth noise, float32.

    The noise is white noise low-passed by a Gaussian of sigma NOISE_SIGMA_PX and scaled to
    standard deviation NOISE_STD: network outputs are smooth, and white noise would give them
    a total variation tens of times that of real outputs.
    """
    import cv2

    from ssl_pose import coords
    from ssl_pose.data.targets import render_targets

    keypoints = coords.frame_to_input(keypoints_frame_px, spec.frame_size, spec.input_size)
    maps = render_targets(keypoints.astype(np.float32), spec, spec.input_size).numpy()
    noise = rng.normal(0.0, 1.0, maps.shape).astype(np.float32)
    noise = np.stack([cv2.GaussianBlur(noise[..., c], (0, 0), NOISE_SIGMA_PX)
                      for c in range(maps.shape[-1])], axis=-1)
    return (maps + noise * (NOISE_STD / noise.std())).astype(np.float32)


def _wall_times(fn, repeats: int) -> np.ndarray:
    """Wall time in seconds of each of ``repeats`` calls of ``fn()``."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return np.asarray(times)


def _time(fn, repeats: int) -> dict[str, float]:
    """Median, 90th-percentile and least wall time of ``fn()`` in ms, after 5 untimed calls
    (the least is the closest to an idle machine's figure when others share the CPU)."""
    for _ in range(5):
        fn()
    ms = _wall_times(fn, repeats) * 1e3
    return {"median_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90)),
            "min_ms": float(ms.min())}


def bench_postprocess(repeats: int, seed: int) -> dict[str, dict[str, float]]:
    """Post-processing time per frame (see the module docstring)."""
    from ssl_pose import confidence
    from ssl_pose.config import ENDOVIS_SPEC, RMIT_SPEC
    from ssl_pose.postprocess import parse_multi, parse_single

    rng = np.random.default_rng(seed)
    endovis = _noisy_targets(ENDOVIS_INSTRUMENTS, ENDOVIS_SPEC, rng)
    rmit = _noisy_targets(RMIT_INSTRUMENT, RMIT_SPEC, rng)
    found = parse_multi(endovis, None, ENDOVIS_SPEC)
    print(f"postprocess: EndoVis stand-in {endovis.shape}, TV "
          f"{float(confidence.total_variation_np(endovis)):.0f}, noise std {NOISE_STD} "
          f"(sigma {NOISE_SIGMA_PX} px), {len(found)} instruments parsed; load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    results = {
        "multi, TV in band (high-boost)": _time(lambda: parse_multi(endovis, 800.0, ENDOVIS_SPEC),
                                                repeats),
        "multi, no TV gate": _time(lambda: parse_multi(endovis, None, ENDOVIS_SPEC), repeats),
        f"single {rmit.shape}": _time(lambda: parse_single(rmit, RMIT_SPEC), repeats),
    }
    for name, figures in results.items():
        print(f"  {name:34s} median {figures['median_ms']:6.2f} ms"
              f"   p90 {figures['p90_ms']:6.2f} ms"
              f"   min {figures['min_ms']:6.2f} ms   ({repeats} calls)")
    return results


def bench_pipeline(repeats: int, seed: int) -> dict[str, float]:
    """Training input throughput: the labelled EndoVis stream at 256 x 320 with the EndoVis
    augmentation policy, batch 5, all cores (target: at least 100 images/s on 2 cores).

    Runs on the synthetic stand-in (quick profile, generated on first use); frames are cached
    resized first (``ssl_pose.data.images.cache_frames``), so the figure is the steady state
    of a training run. Both the wall rate and the CPU time per image are printed: the latter
    is what the pipeline takes from training on a shared CPU.
    """
    from ssl_pose import config
    from ssl_pose.data import pipeline, sources
    from ssl_pose.training.settings import DataSettings, LoopSettings

    spec = config.ENDOVIS_SPEC
    source = sources.resolve_source(spec.name, profile="quick")
    records, _ = sources.load_split(source, "train")
    table = pipeline.make_frame_table([r for r in records if r.labelled], spec, spec.input_size,
                                      "labelled training frames")
    settings = pipeline.PipelineSettings(spec.input_size, batch_size=LoopSettings.batch_size,
                                         augment_policy="endovis",
                                         label_noise=DataSettings.label_noise,
                                         labelled_fraction=DataSettings.labelled_fraction,
                                         seed=seed)
    batches = iter(pipeline.build_train_dataset("labelled", spec, table, settings))
    for _ in range(10):
        next(batches)
    n = max(repeats // 2, 20)
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(n):
        next(batches)["image"].numpy()
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    result = {"images_per_s": 5 * n / wall, "cpu_ms_per_image": 1e3 * cpu / (5 * n)}
    print(f"pipeline: EndoVis labelled stream 256x320, policy 'endovis', batch 5, {n} batches: "
          f"{result['images_per_s']:.1f} images/s, {result['cpu_ms_per_image']:.1f} ms CPU per "
          f"image; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    return result


MODEL_PRECISIONS = ("float32", "mixed_bfloat16")
# Forward plus backward (gradients of activations and of weights) of a convolution network:
# about three forward passes of arithmetic, the usual estimate of a training step's FLOP.
TRAIN_FLOP_FACTOR = 3
FROZEN = "frozen"  # label of the frozen-weight figures
RESULTS_LINE = "benchmark results: "  # the child's results, one JSON line
REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _time_calls(fn, repeats: int) -> dict[str, float]:
    """First-call, median and least wall time of ``fn()`` in seconds (one untimed call after the
    first, then ``repeats`` timed calls)."""
    start = time.perf_counter()
    fn()
    first = time.perf_counter() - start
    fn()
    times = _wall_times(fn, repeats)
    return {"first_s": first, "median_s": float(np.median(times)), "min_s": float(min(times))}


def _settings(method: str, precision: str, base_features: int, depth: int, height: int,
              width: int, seed: int):
    """The resolved TrainSettings of ``method`` at batch 5 that the benchmarks time."""
    from ssl_pose.training import settings as S

    return S.resolve(S.TrainSettings(
        method=method,
        model=S.ModelSettings(base_features=base_features, depth=depth),
        data=S.DataSettings(input_size=(height, width)),
        loop=S.LoopSettings(batch_size=5, seed=seed, precision=precision)))


def _trainer(method: str, precision: str, base_features: int, depth: int, height: int,
             width: int, seed: int, run_dir: str):
    """``(settings, loop.Trainer)`` of ``method`` at batch 5, its run files in ``run_dir``."""
    import tensorflow as tf

    from ssl_pose.training import loop

    settings = _settings(method, precision, base_features, depth, height, width, seed)
    return settings, loop.Trainer(settings, run_dir, tf.distribute.get_strategy(), chief=True,
                                  config=loop.model_config(settings), model_fn=None)


def _inference_model(precision: str, base_features: int, depth: int, height: int, width: int,
                     seed: int):
    """The network ``_trainer`` builds, without the Trainer: a process whose convolutions
    assume frozen weights must not build one (``hardware.check_weights_can_train``)."""
    import keras

    from ssl_pose.model import build_dau_net
    from ssl_pose.training import loop

    settings = _settings("supervised", precision, base_features, depth, height, width, seed)
    keras.utils.set_random_seed(seed)
    old = keras.mixed_precision.global_policy()
    keras.mixed_precision.set_global_policy(precision)
    try:
        return build_dau_net(**loop.model_config(settings))
    finally:
        keras.mixed_precision.set_global_policy(old)


def _uniform_frames(rng, batch: int, height: int, width: int, channels: int):
    """A float32 (batch, height, width, channels) tensor of values uniform in [-1, 1]."""
    import tensorflow as tf

    return tf.constant(rng.uniform(-1, 1, (batch, height, width, channels)), tf.float32)


def _training_batch(settings, rng) -> dict:
    """A batch of 5 at the settings' input size: uniform images in [-1, 1] and targets, all
    samples labelled (the loss terms cost the same for any mask)."""
    import tensorflow as tf

    size = settings.data.input_size
    return {"image": _uniform_frames(rng, 5, *size, 3),
            "targets": _uniform_frames(rng, 5, *size, settings.spec.num_maps),
            "label_mask": tf.ones([5])}


def _model_step_fns(precision: str, base_features: int, depth: int, height: int, width: int,
                    seed: int, run_dir: str, training: bool = True) -> dict:
    """Callables of one precision: 3x3 convolution, inference b1 / b8 and, with ``training``,
    the training loop's own supervised step (``ssl_pose.training.loop.Trainer``, run files in
    ``run_dir``) at b5; without it no Trainer is built (``_inference_model``)."""
    import keras
    import tensorflow as tf

    if training:
        settings, trainer = _trainer("supervised", precision, base_features, depth, height,
                                     width, seed, run_dir)
        model = trainer.model
    else:
        model = _inference_model(precision, base_features, depth, height, width, seed)
    old = keras.mixed_precision.global_policy()
    keras.mixed_precision.set_global_policy(precision)
    try:
        conv = keras.layers.Conv2D(64, 3, padding="same")
    finally:
        keras.mixed_precision.set_global_policy(old)
    rng = np.random.default_rng(seed)
    conv_input, b1, b8 = (_uniform_frames(rng, batch, height, width, channels)
                          for batch, channels in ((1, 64), (1, 3), (8, 3)))
    infer = tf.function(lambda x: model(x, training=False), autograph=False)
    fns = {"conv 3x3 64->64 b1": (tf.function(conv, autograph=False), conv_input),
           "inference b1": (infer, b1),
           "inference b8": (infer, b8)}
    if training:
        fns["training step b5"] = (trainer.train_step, _training_batch(settings, rng))
    return fns, model


def _time_model_calls(label: str, fns: dict, gflop: float, conv_flop: float,
                      repeats: int) -> dict[str, dict[str, float]]:
    """Times each ``name -> (fn, argument)`` of ``fns`` and prints its line: seconds, the
    GFLOP/s its FLOP imply and the ratio to the convolution's rate (the first entry). Results
    are keyed ``"<label> <name>"``."""
    flop_per_call = {"conv 3x3 64->64 b1": conv_flop / 1e9, "inference b1": gflop,
                     "inference b8": 8 * gflop, "training step b5": TRAIN_FLOP_FACTOR * 5 * gflop}
    results, conv_rate = {}, None
    for name, (fn, arg) in fns.items():
        figures = _time_calls(lambda f=fn, a=arg: f(a), repeats)
        figures["gflop_s"] = flop_per_call[name] / figures["median_s"]
        conv_rate = conv_rate or figures["gflop_s"]
        figures["ratio_to_conv"] = figures["gflop_s"] / conv_rate
        results[f"{label} {name}"] = figures
        print(f"  {label:14s} {name:20s} first {figures['first_s']:7.3f} s   median "
              f"{figures['median_s']:7.3f} s   min {figures['min_s']:7.3f} s   "
              f"{figures['gflop_s']:6.1f} GFLOP/s ({figures['ratio_to_conv']:.2f} x conv)")
    return results


def _frozen_weight_figures(repeats: int, seed: int, base_features: int, depth: int,
                           height: int, width: int, precisions: tuple[str, ...]) -> dict:
    """The convolution and inference figures of ``bench_model`` timed in a child process with
    frozen weights; prints the child's figure lines, returns its results keyed
    ``"<precision> frozen <figure>"``. Raises RuntimeError with the child's output if it fails."""
    argv = [sys.executable, "-m", "experiments.benchmark", "--what=model",
            "--model_inference_only", f"--model_repeats={repeats}", f"--seed={seed}",
            f"--model_base_features={base_features}", f"--model_depth={depth}",
            f"--model_height={height}", f"--model_width={width}",
            f"--model_precisions={','.join(precisions)}"]
    print(f"  {FROZEN}: {hardware.FROZEN_WEIGHTS_ENV}=1, as predict, evaluate and "
          "pseudo_label run the network, in a child process:", flush=True)
    child = subprocess.run(argv, cwd=REPO_ROOT, capture_output=True, text=True,
                           env={**os.environ, hardware.FROZEN_WEIGHTS_ENV: "1"})
    if child.returncode:
        raise RuntimeError(f"the frozen-weight benchmark failed (exit status "
                           f"{child.returncode}):\n{child.stdout[-2000:]}{child.stderr[-4000:]}")
    results = {}
    for line in child.stdout.splitlines():
        if line.startswith(RESULTS_LINE):
            results = {name: figures for name, figures
                       in json.loads(line[len(RESULTS_LINE):]).items() if name != "model"}
        elif line.startswith("  ") and " first " in line:
            print(line)
    return results


def bench_model(repeats: int, seed: int, base_features: int = 64, depth: int = 3,
                height: int = 256, width: int = 320,
                precisions: tuple[str, ...] = MODEL_PRECISIONS,
                inference_only: bool = False) -> dict[str, dict[str, float]]:
    """DAU-Net inference and training-step times in ``precisions`` (module docstring);
    ``inference_only``: the convolution and inference figures only, no child. Figures are
    labelled ``"<precision> frozen"`` where the environment sets frozen weights.

    Returns ``{"<precision> <figure>": {"first_s", "median_s", "min_s", "gflop_s",
    "ratio_to_conv"}}``, the child's ``{"<precision> frozen <figure>": {...}}`` (unless
    ``inference_only``) and ``{"model": {"gflop_per_frame", "peak_rss_mb"}}``.
    """
    from ssl_pose.model.flops import forward_flops

    frozen = os.environ.get(hardware.FROZEN_WEIGHTS_ENV) == "1"
    conv_flop = 2 * height * width * 64 * 64 * 9 + height * width * 64
    results: dict[str, dict[str, float]] = {}
    gflop = None
    print(f"model: DAU-Net-{base_features}-{depth} at {height} x {width}, {repeats} timed calls; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs; TensorFlow's oneDNN "
          f"kernels {'on' if hardware.onednn_kernels_on() else 'off'}")
    for precision in precisions:
        with tempfile.TemporaryDirectory(prefix="ssl-pose-bench-") as run_dir:
            fns, model = _model_step_fns(precision, base_features, depth, height, width, seed,
                                         run_dir, training=not inference_only)
            if gflop is None:
                gflop = forward_flops(model, height, width) / 1e9
                print(f"  forward: {gflop:.4g} GFLOP per frame (convolutions)")
            label = f"{precision} {FROZEN}" if frozen else precision
            results.update(_time_model_calls(label, fns, gflop, conv_flop, repeats))
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"  peak resident memory {peak_mb:.0f} MB; training GFLOP estimated as "
          f"{TRAIN_FLOP_FACTOR} x forward")
    results["model"] = {"gflop_per_frame": gflop, "peak_rss_mb": peak_mb}
    if not inference_only:
        results.update(_frozen_weight_figures(repeats, seed, base_features, depth, height,
                                              width, precisions))
    return results


def bench_vat(repeats: int, seed: int, base_features: int = 64, depth: int = 3,
              height: int = 256, width: int = 320) -> dict[str, dict[str, float]]:
    """The VAT and supervised training steps, float32 (module docstring).

    Returns ``{"vat step b5": {...}, "supervised step b5": {...}}`` of ``_time_calls``' figures
    and ``{"vat": {"median_ratio"}}``, the VAT step's median over the supervised one's.
    """
    print(f"vat: DAU-Net-{base_features}-{depth} at {height} x {width}, float32, batch 5, "
          f"{repeats} timed calls; load average {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} CPUs")
    results: dict[str, dict[str, float]] = {}
    for method in ("vat", "supervised"):
        with tempfile.TemporaryDirectory(prefix="ssl-pose-bench-") as run_dir:
            settings, trainer = _trainer(method, "float32", base_features, depth, height,
                                         width, seed, run_dir)
            batch = _training_batch(settings, np.random.default_rng(seed))  # same for both
            figures = _time_calls(lambda: trainer.train_step(batch), repeats)
        results[f"{method} step b5"] = figures
        print(f"  {method:10s} step b5   first {figures['first_s']:7.3f} s   median "
              f"{figures['median_s']:7.3f} s   min {figures['min_s']:7.3f} s")
    ratio = results["vat step b5"]["median_s"] / results["supervised step b5"]["median_s"]
    print(f"  a VAT step costs {ratio:.2f} supervised steps (medians)")
    results["vat"] = {"median_ratio": ratio}
    return results


def bench_predict(checkpoint: str, input_path: str, batch_size: int = 8) -> dict[str, float]:
    """Frames per second of the predict pipeline, end to end (module docstring).

    Returns ``{"frames", "first_frames_per_s", "frames_per_s"}`` (first and second pass).
    """
    from ssl_pose import video, video_prediction
    from ssl_pose.predictor import Predictor

    predictor = Predictor.from_run_dir(checkpoint, batch_size=batch_size)
    source = video.open_frames(input_path)
    print(f"predict: {source.kind} {input_path}, {predictor.spec.name} at "
          f"{predictor.input_size[0]} x {predictor.input_size[1]}, batch {batch_size}; load "
          f"average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    rates, frames = [], [0]
    for _ in range(2):
        frames[0] = 0
        start = time.perf_counter()
        video_prediction.run(source, 0, predictor,
                             lambda frame, entry: frames.__setitem__(0, frames[0] + 1),
                             batch_size)
        rates.append(frames[0] / (time.perf_counter() - start))
    print(f"  {frames[0]} frames: {rates[0]:.1f} frames/s first pass (tracing included), "
          f"{rates[1]:.1f} frames/s second pass")
    return {"frames": frames[0], "first_frames_per_s": rates[0], "frames_per_s": rates[1]}


BENCHMARKS = {"model": bench_model, "pipeline": bench_pipeline, "postprocess": bench_postprocess,
              "predict": bench_predict, "vat": bench_vat}


def main(argv):
    del argv
    configured = bool(FLAGS.predict_checkpoint and FLAGS.predict_input)
    names = ([n for n in sorted(BENCHMARKS) if n != "predict" or configured]
             if FLAGS.what == ["all"] else FLAGS.what)
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        raise app.UsageError(f"unknown benchmark(s) {unknown}; "
                             f"expected all or some of {sorted(BENCHMARKS)}")
    if "predict" in names and not configured:
        raise app.UsageError("--what=predict needs --predict_checkpoint and --predict_input")
    if "vat" in names or ("model" in names and not FLAGS.model_inference_only):
        try:
            hardware.check_weights_can_train()  # the training-step figures
        except ValueError as e:
            raise app.UsageError(str(e)) from None
    for name in names:
        if name == "predict":
            bench_predict(FLAGS.predict_checkpoint, FLAGS.predict_input,
                          FLAGS.predict_batch_size)
        elif name == "model":
            results = bench_model(FLAGS.model_repeats, FLAGS.seed, FLAGS.model_base_features,
                                  FLAGS.model_depth, FLAGS.model_height, FLAGS.model_width,
                                  tuple(FLAGS.model_precisions), FLAGS.model_inference_only)
            if FLAGS.model_inference_only:
                print(RESULTS_LINE + json.dumps(results))
        elif name == "vat":
            bench_vat(FLAGS.model_repeats, FLAGS.seed, FLAGS.model_base_features,
                      FLAGS.model_depth, FLAGS.model_height, FLAGS.model_width)
        else:
            BENCHMARKS[name](repeats=FLAGS.repeats, seed=FLAGS.seed)


if __name__ == "__main__":
    define_flags()
    cli.run(main)
