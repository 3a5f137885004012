"""The four training methods: their losses on hand-computed inputs, VAT's perturbation, the
mean teacher's and VAT's loss terms on one batch with dropout, the mean teacher's EMA
recurrence, the pseudo-label confidence rules, and a few dozen training steps of each on a tiny
network fed by the real input pipeline on the smoke stand-in."""
import dataclasses
import math

import keras
import numpy as np
import pytest
import tensorflow as tf

from ssl_pose.data import sources
from ssl_pose.model import build_dau_net, set_dropout_seed
from ssl_pose.run_dir import restore_weights
from ssl_pose.training import model_config, train
from ssl_pose.training import settings as S
from ssl_pose.training.data import training_dataset_fn
from ssl_pose.pseudo_labelling import ConfidenceRule
from ssl_pose.training.schedules import sigmoid_rampup
from ssl_pose.training.mean_teacher import MeanTeacherTask
from ssl_pose.training.supervised import SupervisedTask
from ssl_pose.training import vat
from ssl_pose.training.vat import VATTask, adversarial_perturbation, normalize, vat_loss

H, W, BATCH = 32, 40, 5


def tiny_settings(method, iterations=24, dropout=0.1, **loop):
    return S.TrainSettings(
        method=method,
        model=S.ModelSettings(base_features=4, depth=2, dropout=dropout),
        data=S.DataSettings(input_size=(H, W), augment="none", label_noise=0.0),
        optimizer=S.OptimizerSettings(learning_rate=3e-3),
        loop=S.LoopSettings(iterations=iterations, batch_size=BATCH, log_every=1000,
                            summary_every=1000, image_summary_every=1000, **loop),
        # Pseudo-labelling without a teacher's folder: the original's zero targets.
        pseudo_label=S.PseudoLabelSettings(zero_unlabelled_targets=method == S.PSEUDO_LABEL),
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


def jtj_product(model, x, u):
    """J^T J u by reverse-over-reverse autodiff (J u = d/dv <J^T v, u>), independent of the
    forward-mode product VAT uses."""
    x = tf.convert_to_tensor(x)
    with tf.GradientTape() as outer:
        with tf.GradientTape() as inner:
            inner.watch(x)
            y = model(x, training=True)
        v = tf.zeros_like(y)
        outer.watch(v)
        with tf.GradientTape() as vjp:
            vjp.watch(x)
            y = model(x, training=True)
        jt_v = vjp.gradient(y, x, output_gradients=v)
        ju = outer.gradient(tf.reduce_sum(jt_v * u), v)
    with tf.GradientTape() as back:
        back.watch(x)
        y = model(x, training=True)
    return back.gradient(y, x, output_gradients=ju)


def expected_perturbation(model, x, seed, epsilon):
    """eps * normalize(J^T J normalize(d)), d ~ N(0, I) from ``seed``."""
    u = normalize(tf.random.stateless_normal(tf.shape(x), seed=seed))
    return epsilon * normalize(jtj_product(model, x, u)).numpy()


def cosine(a, b):
    a, b = np.ravel(a), np.ravel(b)
    return float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))


@pytest.mark.slow
def test_vat_perturbation_has_norm_epsilon_and_the_jtj_direction():
    model = build_dau_net(base_features=4, depth=2, num_outputs=9, dropout=0.0)
    images = tf.random.stateless_uniform([2, H, W, 3], [1, 2], -1.0, 1.0)
    clean = model(images, training=True)
    seed = tf.constant([3, 4])
    r = adversarial_perturbation(model, images, clean, seed, xi=1e-6, epsilon=10.0).numpy()
    np.testing.assert_allclose(np.sqrt((r**2).sum(axis=(1, 2))), 10.0, rtol=1e-4)
    assert cosine(r, expected_perturbation(model, images, seed, 10.0)) >= 0.99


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


def one_batch(labelled=4, unlabelled=1):
    n = labelled + unlabelled
    return {"image": tf.random.stateless_uniform([n, H, W, 3], [7, 1], -1.0, 1.0),
            "targets": tf.random.stateless_uniform([n, H, W, 9], [7, 2], 0.0, 1.0),
            "label_mask": tf.constant([1.0] * labelled + [0.0] * unlabelled)}


def by_hand_supervised(predictions, batch):
    """Mean over labelled samples of each sample's MSE (numpy)."""
    mse = ((predictions - batch["targets"].numpy()) ** 2).mean(axis=(1, 2, 3))
    mask = batch["label_mask"].numpy()
    return float((mse * mask).sum() / mask.sum())


def test_mean_teacher_total_for_one_batch_with_dropout():
    """total = supervised + w(t) * xi * MSE(teacher, student); the teacher (a copy of the
    student at the start) keeps its own dropout masks."""
    settings = S.resolve(dataclasses.replace(
        tiny_settings("mean_teacher"),
        mean_teacher=S.MeanTeacherSettings(consistency=0.1, rampup_steps=100)))
    config = model_config(settings)
    model = build_dau_net(**config)
    task = MeanTeacherTask(settings)
    task.build(model, lambda: build_dau_net(**config))
    batch = one_batch()
    set_dropout_seed(model, tf.constant([2, 5]))
    teacher_states = [v for v in task.teacher.variables if "seed_generator" in v.path]
    saved = [v.numpy() for v in teacher_states]
    terms, _ = task.compute_losses(model, batch, tf.constant(50, tf.int64), tf.constant([1, 1]))
    for v, value in zip(teacher_states, saved):  # replay the teacher's masks
        v.assign(value)
    teacher = task.teacher(batch["image"], training=True).numpy()
    student = model(batch["image"], training=True).numpy()
    assert np.abs(teacher - student).max() > 1e-3  # same weights, other masks
    consistency = float(((teacher - student) ** 2).mean())
    supervised = by_hand_supervised(student, batch)
    weight = math.exp(-5 * (1 - 50 / 100) ** 2) * 0.1
    assert float(terms["supervised"]) == pytest.approx(supervised, rel=1e-5)
    assert float(terms["consistency"]) == pytest.approx(consistency, rel=1e-5)
    assert float(terms["total"]) == pytest.approx(supervised + weight * consistency, rel=1e-5)


@pytest.mark.slow
def test_vat_total_for_one_batch_with_dropout():
    """total = supervised + MSE(f(x), f(x + r_adv)), all passes with the step's masks."""
    settings = S.resolve(dataclasses.replace(tiny_settings("vat"),
                                             vat=S.VATSettings(epsilon=0.5)))
    model = build_dau_net(**model_config(settings))
    batch, seed = one_batch(), tf.constant([3, 3])
    set_dropout_seed(model, tf.constant([4, 9]))
    terms, _ = VATTask(settings).compute_losses(model, batch, tf.constant(0, tf.int64), seed)
    clean = model(batch["image"], training=True).numpy()
    r_adv = expected_perturbation(model, batch["image"], seed, 0.5)
    adversarial = model(batch["image"] + r_adv, training=True).numpy()
    vat = float(((clean - adversarial) ** 2).mean())
    supervised = by_hand_supervised(clean, batch)
    assert float(terms["vat"]) == pytest.approx(vat, rel=1e-4) and vat > 0
    assert float(terms["total"]) == pytest.approx(supervised + vat, rel=1e-4)


@pytest.mark.slow
@pytest.mark.parametrize("power_iterations", [1, 2])
def test_a_vat_step_takes_j_transpose_from_its_clean_pass(power_iterations, monkeypatch):
    """No pass of the network of its own for the power iterations' J^T: the clean pass's tape
    gives it, to the loss a pass of its own gives."""
    settings = S.resolve(dataclasses.replace(
        tiny_settings("vat"), vat=S.VATSettings(power_iterations=power_iterations)))
    model = build_dau_net(**model_config(settings))
    set_dropout_seed(model, tf.constant([4, 9]))
    batch, seed = one_batch(), tf.constant([1, 2])
    own_pass = vat_loss(model, batch["image"], model(batch["image"], training=True), seed, 1e-6,
                        settings.vat.epsilon, power_iterations)

    def no_pass_of_its_own(*args):
        raise AssertionError("a pass of its own for J^T")

    monkeypatch.setattr(vat, "_transpose_of_a_new_pass", no_pass_of_its_own)
    terms, _ = VATTask(settings).compute_losses(model, batch, tf.constant(0, tf.int64), seed)
    assert float(terms["vat"]) == pytest.approx(float(own_pass), rel=1e-4) and own_pass > 0

EMA_DECAY = 0.9


@pytest.fixture(scope="module")
def mean_teacher_run(smoke_source, tmp_path_factory):
    """A 2-step mean-teacher run (EMA decay 0.9, consistency 1, ramp-up over 2 steps, dropout
    0.1) checkpointed after each step: ``(settings, model_dir)``."""
    base = tiny_settings("mean_teacher", iterations=2, checkpoint_every=1)
    settings = dataclasses.replace(
        base, model=dataclasses.replace(base.model, dropout=0.1),
        mean_teacher=S.MeanTeacherSettings(ema_decay=EMA_DECAY, consistency=1.0, rampup_steps=2))
    model_dir = tmp_path_factory.mktemp("mean_teacher")
    train(settings, dataset_fn(settings, smoke_source), str(model_dir), progress_stream=_Null())
    return settings, model_dir


@pytest.mark.slow
def test_the_loop_seeds_the_students_dropout_and_checkpoints_it(mean_teacher_run):
    _, model_dir = mean_teacher_run
    reader = tf.train.load_checkpoint(str(model_dir))
    names = [k for k in reader.get_variable_to_shape_map() if k.startswith("dropout_seed/")]
    assert len(names) == 2
    assert [bool(reader.get_tensor(k)) for k in names if reader.get_tensor(k).ndim == 0] == [True]


@pytest.mark.slow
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
    for step, h in enumerate(result.history):
        if method == "mean_teacher":  # xi = 1, T = 20,000 steps
            weight = math.exp(-5 * (1 - step / 20_000) ** 2)
            assert h["total"] == pytest.approx(h["supervised"] + weight * h["consistency"],
                                               rel=1e-5)
        elif method == "vat":
            assert h["total"] == pytest.approx(h["supervised"] + h["vat"], rel=1e-5)
            assert h["vat"] > 0
    model = build_dau_net(**model_config(S.resolve(settings)))
    restore_weights(model, str(tmp_path))
    assert (tmp_path / "settings.json").is_file() and (tmp_path / "model_config.json").is_file()


@pytest.mark.slow
def test_mean_teacher_weights_follow_the_ema_recurrence(mean_teacher_run):
    """After each of 2 steps, teacher_k == d * teacher_{k-1} + (1 - d) * student_k for every
    weight, with teacher_0 = the initial student (rebuilt from the run's seed)."""
    settings, model_dir = mean_teacher_run
    config = model_config(S.resolve(settings))
    keras.utils.set_random_seed(settings.loop.seed)
    student0 = build_dau_net(**config)
    expected = [w.numpy() for w in student0.weights]
    for k in (1, 2):
        student, teacher = build_dau_net(**config), build_dau_net(**config)
        ckpt = tf.train.Checkpoint(model=student, teacher=teacher)
        ckpt.restore(str(model_dir / f"ckpt-{k}")).expect_partial()
        students = [w.numpy() for w in student.weights]
        expected = [EMA_DECAY * t + (1 - EMA_DECAY) * s for t, s in zip(expected, students)]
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
