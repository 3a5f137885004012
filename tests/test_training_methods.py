"""The four training methods: their losses on hand-computed inputs, VAT's perturbation, the
mean teacher's EMA recurrence, the pseudo-label confidence rules, and a few dozen training steps
of each on a tiny network fed by the real input pipeline on the smoke stand-in."""
import dataclasses
import math

import keras
import numpy as np
import pytest
import tensorflow as tf

from ssl_pose.data import sources
from ssl_pose.model import build_dau_net, restore_weights
from ssl_pose.training import model_config, train
from ssl_pose.training import settings as S
from ssl_pose.training.data import training_dataset_fn
from ssl_pose.training.pseudo_label import ConfidenceRule
from ssl_pose.training.schedules import sigmoid_rampup
from ssl_pose.training.supervised import SupervisedTask
from ssl_pose.training.vat import adversarial_perturbation, normalize, vat_loss

H, W, BATCH = 32, 40, 5


def tiny_settings(method, iterations=24, **loop):
    return S.TrainSettings(
        method=method,
        model=S.ModelSettings(base_features=4, depth=2, dropout=0.0),
        data=S.DataSettings(input_size=(H, W), augment="none", label_noise=0.0),
        optimizer=S.OptimizerSettings(learning_rate=3e-3),
        loop=S.LoopSettings(iterations=iterations, batch_size=BATCH, log_every=1000,
                            summary_every=1000, image_summary_every=1000, **loop),
        pseudo_label=S.PseudoLabelSettings(zero_unlabelled_targets=True),
    )


@pytest.fixture(scope="module")
def smoke_source(smoke_endovis_root):
    return sources.resolve_source("endovis", data_root=smoke_endovis_root)


def dataset_fn(settings, source):
    """The run's real input pipeline (the method's stream) on the smoke stand-in."""
    return training_dataset_fn(S.resolve(settings), source)[0]


def test_supervised_loss_is_masked_mean_of_per_sample_mse():
    predictions = tf.zeros([3, 2, 2, 1])
    targets = tf.stack([tf.fill([2, 2, 1], 1.0), tf.fill([2, 2, 1], 2.0),
                        tf.fill([2, 2, 1], 100.0)])
    batch = {"targets": targets, "label_mask": tf.constant([1.0, 1.0, 0.0])}
    task = SupervisedTask(S.TrainSettings())
    assert float(task.supervised_loss(predictions, batch)) == pytest.approx((1 + 4) / 2)
    scaled = SupervisedTask(S.TrainSettings(loop=S.LoopSettings(loss_scale_factor=1.25)))
    assert float(scaled.supervised_loss(predictions, batch)) == pytest.approx(2.5 * 1.25)
    no_labels = {"targets": targets, "label_mask": tf.zeros([3])}
    assert float(task.supervised_loss(predictions, no_labels)) == 0.0


def test_resolve_fills_the_papers_per_dataset_defaults():
    endovis = S.resolve(S.TrainSettings(dataset="endovis", method="vat"))
    assert (endovis.model.dropout, endovis.data.augment, endovis.data.input_size) == (
        0.1, "endovis", (256, 320))
    assert endovis.loop.checkpoint_every == 250 and endovis.labelled_per_batch == 4
    rmit = S.resolve(S.TrainSettings(dataset="rmit"))
    assert (rmit.model.dropout, rmit.data.augment, rmit.data.input_size) == (
        0.3, "rmit_heavy", (288, 384))
    assert rmit.loop.checkpoint_every == 200 and rmit.labelled_per_batch == 5
    assert (rmit.optimizer.learning_rate, rmit.loop.iterations, rmit.loop.batch_size) == (
        1e-3, 50_000, 5)
    crops = S.resolve(S.TrainSettings(dataset="rmit", data=S.DataSettings(
        rmit_crops=True, joints=["Tip1", "Tip2", "Shaft"])))
    assert crops.data.input_size == (128, 128) and crops.data.joints == ("Tip1", "Tip2", "Shaft")
    assert model_config(crops)["num_outputs"] == 3
    with pytest.raises(ValueError, match="rmit_crops .* for dataset 'rmit' with method"):
        S.resolve(S.TrainSettings(dataset="endovis", data=S.DataSettings(rmit_crops=True)))
    with pytest.raises(ValueError, match="unknown joint 'Tip9'"):
        S.resolve(S.TrainSettings(dataset="rmit", data=S.DataSettings(joints=("Tip9",))))


def test_sigmoid_rampup_values():
    assert float(sigmoid_rampup(0, 20_000)) == pytest.approx(math.exp(-5))
    assert float(sigmoid_rampup(10_000, 20_000)) == pytest.approx(math.exp(-1.25))
    assert float(sigmoid_rampup(20_000, 20_000)) == 1.0
    assert float(sigmoid_rampup(30_000, 20_000)) == 1.0


def test_vat_normalize_hand_example_and_unit_norm():
    d = tf.constant([[3.0, -4.0]])[None, :, :, None]  # (1, 1, 2, 1)
    np.testing.assert_allclose(normalize(d).numpy().ravel(), [0.6, -0.8], rtol=1e-6)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(2, 8, 10, 3)).astype(np.float32)
    n = normalize(d).numpy()
    np.testing.assert_allclose(np.sqrt((n**2).sum(axis=(1, 2))), 1.0, rtol=1e-5)
    # invariant to the scale of d, however small (the power iteration's gradient is ~xi^2)
    np.testing.assert_allclose(normalize(d * 1e-20).numpy(), n, rtol=1e-4, atol=1e-7)


def test_vat_perturbation_has_norm_epsilon_per_sample_and_channel():
    model = build_dau_net(base_features=4, depth=2, num_outputs=9, dropout=0.0)
    images = tf.random.stateless_uniform([2, H, W, 3], [1, 2], -1.0, 1.0)
    clean = model(images, training=True)
    r = adversarial_perturbation(model, images, clean, tf.constant([3, 4]), xi=1e-6,
                                 epsilon=10.0).numpy()
    np.testing.assert_allclose(np.sqrt((r**2).sum(axis=(1, 2))), 10.0, rtol=1e-4)


def test_vat_loss_is_zero_for_a_network_that_ignores_its_input():
    inputs = keras.Input((None, None, 3))
    zeroed = keras.layers.Lambda(lambda x: 0.0 * x)(inputs)
    outputs = keras.layers.Conv2D(9, 1, bias_initializer="ones")(zeroed)
    model = keras.Model(inputs, outputs)
    images = tf.random.stateless_uniform([3, H, W, 3], [5, 6], -1.0, 1.0)
    clean = model(images, training=True)
    r = adversarial_perturbation(model, images, clean, tf.constant([1, 1]), 1e-6, 1.0)
    assert np.all(np.isfinite(r.numpy())) and float(tf.reduce_max(tf.abs(r))) == 0.0
    assert float(vat_loss(model, images, clean, tf.constant([1, 1]), 1e-6, 1.0)) == 0.0


@pytest.mark.parametrize("method", S.METHODS)
def test_each_method_trains_and_writes_a_checkpoint(method, smoke_source, tmp_path):
    settings = tiny_settings(method, iterations=24)
    result = train(settings, dataset_fn(settings, smoke_source), str(tmp_path),
                   progress_stream=_Null())
    assert result.status == "completed" and result.step == 24
    assert result.checkpoint == str(tmp_path / "ckpt-24")
    first = np.mean([h["supervised"] for h in result.history[:4]])
    last = np.mean([h["supervised"] for h in result.history[-4:]])
    assert last < 0.7 * first, (method, first, last)
    expected_terms = {"supervised": {"supervised", "total"},
                      "pseudo_label": {"supervised", "total"},
                      "mean_teacher": {"supervised", "consistency", "total"},
                      "vat": {"supervised", "vat", "total"}}[method]
    assert set(result.history[0]) == expected_terms
    model = build_dau_net(**model_config(S.resolve(settings)))
    restore_weights(model, str(tmp_path))
    assert (tmp_path / "settings.json").is_file() and (tmp_path / "model_config.json").is_file()


def test_mean_teacher_weights_follow_the_ema_recurrence(smoke_source, tmp_path):
    """After each of 2 steps, teacher_k == d * teacher_{k-1} + (1 - d) * student_k for every
    weight, with teacher_0 = the initial student (rebuilt from the run's seed)."""
    decay = 0.9
    base = tiny_settings("mean_teacher", iterations=2)
    settings = dataclasses.replace(
        base, model=dataclasses.replace(base.model, dropout=0.1),
        mean_teacher=S.MeanTeacherSettings(ema_decay=decay, consistency=1.0, rampup_steps=2))
    config = model_config(S.resolve(settings))
    keras.utils.set_random_seed(settings.loop.seed)
    student0 = build_dau_net(**config)
    expected = [w.numpy() for w in student0.weights]
    for k in (1, 2):
        train(settings, dataset_fn(settings, smoke_source), str(tmp_path), stop_at_step=k,
              progress_stream=_Null())
        student, teacher = build_dau_net(**config), build_dau_net(**config)
        ckpt = tf.train.Checkpoint(model=student, teacher=teacher)
        ckpt.restore(tf.train.latest_checkpoint(str(tmp_path))).expect_partial()
        students = [w.numpy() for w in student.weights]
        expected = [decay * t + (1 - decay) * s for t, s in zip(expected, students)]
        assert len(teacher.weights) == len(students) > 0
        for t, e, s in zip(teacher.weights, expected, students):
            np.testing.assert_allclose(t.numpy(), e, rtol=1e-5, atol=1e-7)
        assert not all(np.array_equal(t.numpy(), s) for t, s in zip(teacher.weights, students))


class _Null:
    def write(self, text):
        pass

    def flush(self):
        pass

    def isatty(self):
        return False


def test_confidence_rules_and_their_scaling():
    paper = ConfidenceRule()
    assert paper.is_confident(1001.0, 2) and not paper.is_confident(999.0, 2)
    assert paper.is_confident(401.0, 1) and paper.is_confident(401.0, 0)
    assert not paper.is_confident(400.0, 1)
    original = ConfidenceRule("original")
    assert [original.is_confident(tv, 1) for tv in (350, 500, 800, 1001)] == [
        False, True, False, True]
    small = paper.scaled((32, 40))  # side ratio 1/8
    assert (small.multi_threshold, small.single_threshold, small.band) == (125.0, 50.0,
                                                                          (50.0, 87.5))
    with pytest.raises(ValueError, match="unknown confidence rule 'loose'"):
        ConfidenceRule("loose")
