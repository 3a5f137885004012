"""Figures: the drawing functions on hand-made arrays, random swapping's origin mask, and the
figures command on the smoke profile with the runs it reuses from the cache."""
import os

import cv2
import numpy as np
import pytest

from ssl_pose import config, figures, viz

ENDOVIS, RMIT = config.ENDOVIS_SPEC, config.RMIT_SPEC
NAN = np.nan


def _brightness(image):
    return image.astype(int).sum(axis=-1)


# --- heat maps ---------------------------------------------------------------------------------

def test_heat_map_is_brightest_where_the_map_is_highest():
    values = np.zeros((4, 5), np.float32)
    values[1, 2] = 1.0
    heat = figures.heat_map(values, (8, 10))
    assert heat.shape == (8, 10, 3) and heat.dtype == np.uint8
    # Upsampled x2 with aligned pixel centres, source pixel (1, 2) covers rows 2-3, columns 4-5,
    # each at 0.75 * 0.75 of the peak; every other pixel is lower.
    b = _brightness(heat)
    assert b[2:4, 4:6].min() == b.max()
    assert (b[2:4, 4:6] > np.delete(b, [4, 5], axis=1).max()).all()
    # Monotone colour scale: 0 darkest, 1 brightest, values outside the range clipped.
    ramp = figures.heat_map(np.array([[-1.0, 0.0, 0.5, 1.0, 2.0]]), (1, 5))
    b = _brightness(ramp)[0]
    assert b[1] < b[2] < b[3]
    assert (ramp[0, 0] == ramp[0, 1]).all() and (ramp[0, 3] == ramp[0, 4]).all()


def test_attention_overlay_blends_the_heat_map_over_the_frame():
    frame = np.full((8, 10, 3), 100, np.uint8)
    gate = np.zeros((4, 5, 1), np.float32)
    gate[3, 0] = 1.0
    assert (figures.attention_overlay(frame, gate, alpha=0.0) == frame).all()
    heat = figures.heat_map(gate, (8, 10))
    assert (figures.attention_overlay(frame, gate, alpha=1.0) == heat).all()
    half = figures.attention_overlay(frame, gate, alpha=0.5)
    assert np.abs(half.astype(int) - (100 + heat.astype(int)) / 2).max() <= 1
    b = _brightness(half)
    # Bottom-left, where the gate is open; at the border the map is extended, so the corner
    # pixel gets the full value and its three neighbours 0.75 of it.
    assert np.unravel_index(b.argmax(), b.shape) == (7, 0)
    outside = b.copy()
    outside[6:, :2] = 0
    assert b[6:, :2].min() > outside.max()
    with pytest.raises(ValueError, match="alpha must be in"):
        figures.attention_overlay(frame, gate, alpha=1.5)
    with pytest.raises(ValueError, match="must be a .h, w. map"):
        figures.heat_map(np.zeros((2, 3, 4)), (4, 6))


def test_attention_row_captions_give_the_gate_resolution_and_range():
    frame = np.zeros((8, 10, 3), np.uint8)
    gates = {"up_1": np.full((4, 5, 1), 0.25), "up_0": np.linspace(0.1, 0.9, 80).reshape(8, 10)}
    tiles, captions = figures.attention_row(frame, gates, "seq 5 #3")
    assert [t.shape for t in tiles] == [(8, 10, 3)] * 3
    assert captions == ["seq 5 #3", "up_1 4x5: 0.25..0.25",
                        "up_0 8x10: 0.10..0.90"]  # height x width


# --- random swapping ---------------------------------------------------------------------------

def test_swap_provenance_reverses_the_channels_of_the_second_frames_part():
    image = np.zeros((3, 4, 3), np.uint8)
    image[...] = (10, 20, 30)
    out = figures.swap_provenance(image, np.array([False, False, True, True]))
    assert (out[:, :2] == (10, 20, 30)).all() and (out[:, 2:] == (30, 20, 10)).all()
    mask = np.zeros((3, 4), bool)
    mask[1, 3] = True
    out = figures.swap_provenance(image, mask)
    assert tuple(out[1, 3]) == (30, 20, 10) and (np.delete(out.reshape(-1, 3), 7, 0)
                                                 == (10, 20, 30)).all()
    with pytest.raises(ValueError, match="does not fit"):
        figures.swap_provenance(image, np.zeros(5, bool))


def _swap_sample(value, clasper_x, tf):
    """A 16 x 40 sample of constant ``value`` with one instrument whose claspers are at x."""
    kp = np.full((config.MAX_ANNOTATED_INSTRUMENTS, ENDOVIS.num_joints, 2), NAN, np.float32)
    kp[0, 0] = kp[0, 1] = (clasper_x, 8.0)
    kp[0, 3] = (clasper_x + 10, 8.0)  # shaft to the right: split 20 px left of the claspers
    return {"image": tf.fill((16, 40, 3), value), "maps": tf.zeros((16, 40, ENDOVIS.num_maps)),
            "keypoints": tf.constant(kp)}


def test_swap_origin_marks_exactly_the_partners_columns():
    import tensorflow as tf

    from experiments.figures import swap_with_origin

    # Splits at columns 30 - 20 = 10 (sample) and 35 - 20 = 15 (partner): whichever gives the
    # left part, 5 columns are padded or cropped; the origin mask must follow the real cut.
    for k in range(4):
        sample, partner = _swap_sample(0.5, 30.0, tf), _swap_sample(-0.25, 35.0, tf)
        swapped, from_second = swap_with_origin(sample, partner, tf.constant([k, 1], tf.int64))
        image = swapped["image"].numpy()[..., 0]
        assert from_second.shape == (16, 40)
        assert (from_second == (image == -0.25)).all()
        assert set(np.unique(image[~from_second])) <= {0.5, -1.0}  # sample or zero padding
        assert from_second.any() and (~from_second).any()


# --- labels and predictions --------------------------------------------------------------------

def test_label_figure_adds_a_legend_in_the_joint_colours():
    frame = np.zeros((120, 300, 3), np.uint8)
    kp = np.full((1, RMIT.num_joints, 2), NAN)
    kp[0, RMIT.joint_index("Shaft")] = (50, 40)
    out = figures.label_figure(frame, kp, RMIT)
    assert out.shape == (148, 300, 3)
    assert tuple(out[40, 50]) == viz.JOINT_COLOURS["rmit"]["Shaft"]
    legend = out[120:].reshape(-1, 3)
    for name in RMIT.joint_names:
        assert (legend == viz.JOINT_COLOURS["rmit"][name]).all(axis=1).any(), name


def test_prediction_overlay_draws_discs_and_ground_truth_crosses():
    frame = np.full((100, 200, 3), 90, np.uint8)
    pred = np.full((1, ENDOVIS.num_joints, 2), NAN)
    pred[0, ENDOVIS.joint_index("Head")] = (40, 50)
    gt = np.full((1, ENDOVIS.num_joints, 2), NAN)
    gt[0, ENDOVIS.joint_index("End")] = (150, 30)
    out = figures.prediction_overlay(frame, pred, gt, ENDOVIS)
    assert out.shape == frame.shape and (frame == 90).all()
    assert tuple(out[50, 40]) == viz.GREEN  # the predicted head's disc
    radius = figures.marker_scale(frame)
    assert tuple(out[30, 150]) == viz.CYAN  # the labelled end's cross ...
    assert tuple(out[30 - radius, 150]) == viz.CYAN  # ... along its vertical arm
    assert tuple(out[30 - radius, 150 - radius]) != viz.CYAN  # a cross, not a disc
    none = figures.prediction_overlay(frame, np.zeros((0, ENDOVIS.num_joints, 2)), gt, ENDOVIS)
    assert tuple(none[30, 150]) == viz.CYAN


# --- TV against error --------------------------------------------------------------------------

def test_quartile_means_bins_by_tv_quantiles():
    tv = np.arange(1.0, 9.0)
    error = np.array([8, 7, 6, NAN, 4, 3, 2, 1.0])
    centres, means = figures.quartile_means(tv, error)
    assert list(centres) == [1.5, 3.5, 5.5, 7.5]
    assert list(means) == [7.5, 6.0, 3.5, 1.5]  # the NaN of TV 4 is left out
    _, means = figures.quartile_means(tv, np.where(tv <= 2, NAN, error))
    assert np.isnan(means[0]) and means[1] == 6.0
    with pytest.raises(ValueError, match="equal non-empty"):
        figures.quartile_means(tv, error[:3])


def test_tv_error_plot_returns_an_image_of_the_requested_size():
    rng = np.random.default_rng(0)
    panel = {"title": "endovis", "tv": rng.uniform(500, 900, 20),
             "error_px": np.where(np.arange(20) == 3, NAN, rng.uniform(1, 30, 20)),
             "group": np.array(["seen"] * 12 + ["unseen"] * 8)}
    image = figures.tv_error_plot([panel, dict(panel, title="rmit")], size=(300, 700))
    assert image.shape == (300, 700, 3) and image.dtype == np.uint8
    assert image.std() > 10  # drawn, not a blank canvas
    with pytest.raises(ValueError, match="panel 'bad'"):
        figures.tv_error_plot([dict(panel, title="bad", group=np.array(["a"]))])


def test_title_bar_puts_the_text_above_the_image():
    out = figures.title_bar(np.full((10, 200, 3), 7, np.uint8), "Fig. 4")
    assert out.shape == (40, 200, 3) and (out[30:] == 7).all() and out[:30].max() == 255


# --- the command -------------------------------------------------------------------------------

def _smoke_runner(results, python):
    from ssl_pose.reproduction import profiles, runs

    return runs.Runner(str(results), runs.DataConfig(profiles.get_profile("smoke")),
                       python=python)


def _save_tiny_model(directory, spec):
    import tensorflow as tf

    from ssl_pose.model import build_dau_net
    from ssl_pose.run_dir import save_model_config

    cfg = {"base_features": 4, "depth": 3, "num_outputs": spec.num_maps}
    save_model_config(directory, cfg)
    tf.train.Checkpoint(model=build_dau_net(**cfg)).save(os.path.join(directory, "ckpt"))


def test_missing_tv_report_is_named(tmp_path, fake_python, monkeypatch):
    from experiments.figures import evaluated_run
    from ssl_pose.reproduction.tables import RMIT_64

    monkeypatch.setenv("FAKE_NO_TV_REPORT", "1")
    with pytest.raises(ValueError, match=r"wrote no .*eval-paper/tv_report.csv"):
        evaluated_run(_smoke_runner(tmp_path / "res", fake_python.path), RMIT_64)


@pytest.mark.slow
def test_bad_flags_fail_before_work(synthetic_data_dir, tmp_path, run_command):
    """Through the real entry point (app.run), before anything is trained."""
    proc = run_command("figures", "--profile=huge", f"--results_dir={tmp_path}",
                       expect_ok=False, timeout=300,
                       env={"SSL_POSE_DATA_DIR": synthetic_data_dir, "TF_CPP_MIN_LOG_LEVEL": "2",
                            "SSL_POSE_CACHE_DIR": str(tmp_path / "cache")})
    assert proc.returncode != 0 and "unknown profile 'huge'" in proc.stderr
    assert not os.path.exists(tmp_path / "runs")


@pytest.mark.slow
def test_command_draws_every_figure_from_the_cached_table_runs(synthetic_data_dir, tmp_path,
                                                               fake_python, monkeypatch,
                                                               run_in_process):
    from ssl_pose.reproduction.runs import EvalSpec
    from ssl_pose.reproduction.tables import ENDOVIS_SUPERVISED, RMIT_64

    monkeypatch.setenv("SSL_POSE_DATA_DIR", synthetic_data_dir)
    monkeypatch.setenv("SSL_POSE_CACHE_DIR", str(tmp_path / "cache"))
    # The tables' runs, "trained" by the stand-in commands and given tiny untrained weights:
    # the command must reuse them from the cache, not train.
    runner = _smoke_runner(tmp_path / "results", fake_python.path)
    for run_spec, spec in ((ENDOVIS_SUPERVISED, ENDOVIS), (RMIT_64, RMIT)):
        runner.evaluate(run_spec, EvalSpec("paper"))
        _save_tiny_model(runner.resolve(run_spec).directory, spec)
    out = tmp_path / "figs"
    printed = run_in_process("figures", "--profile=smoke", f"--results_dir={tmp_path / 'results'}",
                             f"--output_dir={out}", "--frames=4").stdout
    assert "[run]" not in printed and printed.count("[cache]") == 4
    expected = {  # name: (minimum height, minimum width)
        "fig4_attention.png": (3 * 200, 3 * 360), "fig6_random_swap.png": (2 * 200, 3 * 360),
        "fig7_labels.png": (300, 2 * 480), "fig_predictions_endovis.png": (2 * 200, 2 * 360),
        "fig_predictions_rmit.png": (2 * 200, 2 * 360), "fig_tv_vs_error.png": (480, 1100)}
    for name, (height, width) in expected.items():
        path = out / name
        assert f"wrote {path}" in printed
        image = cv2.imread(str(path))
        assert image is not None, name
        assert image.shape[0] >= height and image.shape[1] >= width, (name, image.shape)
        assert image.std() > 10, name
