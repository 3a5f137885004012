"""VAT's adversarial direction against the network's explicit input Jacobian, the shared dropout
masks it relies on (eagerly, in tf.function, in checkpoints; under tf.distribute in
test_distribute.py), and its loss term computed by hand."""
import keras
import numpy as np
import pytest
import tensorflow as tf

from ssl_pose.model import build_dau_net, dau_net, set_dropout_seed
from ssl_pose.run_dir import restore_weights
from ssl_pose.model.layers import SeededDropout
from ssl_pose.training import settings as S
from ssl_pose.training import vat
from ssl_pose.training.vat import adversarial_perturbation, normalize, vat_loss

SIDE = 8  # Jacobians are built explicitly: (8 * 8 * 9) x (8 * 8 * 3) for one sample


def tiny_net(dropout=0.0):
    return build_dau_net(base_features=4, depth=2, num_outputs=9, dropout=dropout)


def images(batch=1, side=SIDE, seed=(1, 2)):
    return tf.random.stateless_uniform([batch, side, side, 3], seed, -1.0, 1.0)


def input_jacobian(model, x):
    """The explicit (outputs, inputs) Jacobian of model(x, training=True) for one sample."""
    with tf.GradientTape() as tape:
        tape.watch(x)
        y = model(x, training=True)
    return tape.jacobian(y, x).numpy().reshape(y.shape.num_elements(), x.shape.num_elements())


def expected_direction(jacobian, u):
    """normalize(J^T J u) from the explicit Jacobian, as a (1, H, W, C) array."""
    product = jacobian.T @ (jacobian @ u.numpy().ravel())
    return normalize(product.reshape(u.shape)).numpy()


def cosine(a, b):
    a, b = np.ravel(a), np.ravel(b)
    return float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))


def start_direction(shape, seed):
    """u = normalize(d), d ~ N(0, I) drawn as adversarial_perturbation draws it."""
    return normalize(tf.random.stateless_normal(shape, seed=seed))


@pytest.mark.slow
def test_default_direction_is_normalized_jtj_u_of_the_explicit_jacobian():
    keras.utils.set_random_seed(0)
    model, x = tiny_net(), images()
    jacobian = input_jacobian(model, x)
    cosines = []
    for k in range(4):
        seed = tf.constant([k, 11])
        r = adversarial_perturbation(model, x, model(x, training=True), seed, xi=1e-6,
                                     epsilon=2.0).numpy()
        np.testing.assert_allclose(np.sqrt((r**2).sum(axis=(1, 2))), 2.0, rtol=1e-5)
        cosines.append(cosine(r, expected_direction(jacobian, start_direction(x.shape, seed))))
    assert np.mean(cosines) >= 0.99 and min(cosines) >= 0.98, cosines


@pytest.mark.slow
def test_power_iterations_converge_to_the_top_eigenvector_of_jtj():
    """One input channel and one sample: normalize() is the plain L2 normalisation, so the
    iteration is the power method on J^T J."""
    keras.utils.set_random_seed(3)
    inputs = keras.Input((6, 6, 1))
    hidden = keras.layers.Conv2D(3, 3, padding="same", activation="tanh")(inputs)
    model = keras.Model(inputs, keras.layers.Conv2D(2, 3, padding="same")(hidden))
    x = tf.random.stateless_uniform([1, 6, 6, 1], [4, 5], -1.0, 1.0)
    jacobian = input_jacobian(model, x).astype(np.float64)
    eigenvalues, eigenvectors = np.linalg.eigh(jacobian.T @ jacobian)
    ratio = eigenvalues[-2] / eigenvalues[-1]
    iterations = int(np.ceil(np.log(1e-4) / np.log(ratio)))  # (l2 / l1)^k <= 1e-4
    assert iterations <= 200, ratio
    r = adversarial_perturbation(model, x, model(x, training=True), tf.constant([6, 7]),
                                 xi=1e-6, epsilon=1.0, power_iterations=iterations).numpy()
    assert abs(cosine(r, eigenvectors[:, -1])) >= 0.999
    one = adversarial_perturbation(model, x, model(x, training=True), tf.constant([6, 7]),
                                   xi=1e-6, epsilon=1.0).numpy()
    assert abs(cosine(one, eigenvectors[:, -1])) < abs(cosine(r, eigenvectors[:, -1]))


@pytest.mark.slow
@pytest.mark.parametrize("iterations", [1, 2])
def test_the_direction_through_the_clean_pass_equals_the_one_through_a_pass_of_its_own(
        iterations):
    """VAT's step takes J^T from the tape of its clean pass (``tape_transpose``); with the
    step's masks that is the Jacobian of the same function."""
    keras.utils.set_random_seed(4)
    model, x, seed = tiny_net(dropout=0.1), images(2, 16), tf.constant([2, 3])
    set_dropout_seed(model, tf.constant([8, 9]))
    with tf.GradientTape(persistent=iterations > 1) as tape:
        tape.watch(x)
        clean = model(x, training=True)
    through_clean = adversarial_perturbation(
        model, x, clean, seed, 1e-6, 1.0, iterations,
        transpose=vat.tape_transpose(tape, clean, x)).numpy()
    own = adversarial_perturbation(model, x, clean, seed, 1e-6, 1.0, iterations).numpy()
    np.testing.assert_allclose(through_clean, own, rtol=1e-4, atol=1e-6)
    assert cosine(through_clean, start_direction(x.shape, seed)) < 0.9  # it moved


def test_dropout_masks_follow_the_seed_once_set():
    keras.utils.set_random_seed(0)
    model, x = tiny_net(dropout=0.1), images(2, 16)
    first, second = model(x, training=True), model(x, training=True)
    assert not np.allclose(first, second)  # before set_dropout_seed: fresh masks per call
    set_dropout_seed(model, tf.constant([5, 6]))
    a, b = model(x, training=True).numpy(), model(x, training=True).numpy()
    np.testing.assert_array_equal(a, b)
    set_dropout_seed(model, tf.constant([5, 7]))
    other = model(x, training=True).numpy()
    assert np.abs(other - a).max() > 1e-3

    @tf.function
    def seeded_call(seed):
        set_dropout_seed(model, seed)
        return model(x, training=True)

    np.testing.assert_array_equal(seeded_call(tf.constant([5, 6])).numpy(), a)
    np.testing.assert_array_equal(seeded_call(tf.constant([5, 7])).numpy(), other)
    inference = model(x, training=False).numpy()
    np.testing.assert_array_equal(inference, model(x, training=False).numpy())


def test_dropout_layers_of_one_seed_draw_different_masks_at_the_rate():
    """Two layers sharing one seed, on all-ones input: each drops about `rate` of the units,
    scales the rest by 1 / (1 - rate), and their masks differ."""
    rate, ones = 0.3, tf.ones([1, 100, 100, 1])
    first = SeededDropout(rate, index=0)
    second = SeededDropout(rate, first.dropout_seed, index=1)
    first.dropout_seed.assign([1, 2])
    a, b = first(ones, training=True).numpy(), second(ones, training=True).numpy()
    for out in (a, b):
        np.testing.assert_allclose(np.unique(out), [0.0, 1 / (1 - rate)], rtol=1e-6)
        assert abs((out == 0).mean() - rate) < 0.02  # 10,000 units: std 0.005
    assert (a != b).mean() > 0.2  # independent masks: 2 * 0.3 * 0.7 = 0.42 differ


@pytest.mark.slow
def test_same_seed_gives_the_same_direction_with_dropout():
    keras.utils.set_random_seed(1)
    model, x = tiny_net(dropout=0.1), images(2, 16)
    seed = tf.constant([2, 3])
    directions = []
    for _ in range(2):
        set_dropout_seed(model, tf.constant([8, 9]))
        directions.append(adversarial_perturbation(model, x, model(x, training=True), seed,
                                                   xi=1e-6, epsilon=1.0).numpy())
    np.testing.assert_allclose(directions[0], directions[1], rtol=1e-5, atol=1e-7)


@pytest.mark.slow
def test_vat_loss_is_the_mse_to_the_perturbed_pass_with_the_same_masks():
    keras.utils.set_random_seed(2)
    model, x, seed, eps = tiny_net(dropout=0.1), images(), tf.constant([4, 4]), 0.5
    set_dropout_seed(model, tf.constant([1, 3]))
    clean = model(x, training=True)
    loss = float(vat_loss(model, x, clean, seed, xi=1e-6, epsilon=eps))
    r_adv = eps * expected_direction(input_jacobian(model, x), start_direction(x.shape, seed))
    perturbed = model(x + r_adv, training=True).numpy()
    assert loss == pytest.approx(np.mean((clean.numpy() - perturbed) ** 2), rel=1e-4)
    assert loss > 0


def test_original_power_method_runs_and_has_norm_epsilon():
    keras.utils.set_random_seed(0)
    model, x = tiny_net(dropout=0.1), images(2, 16)
    r = adversarial_perturbation(model, x, model(x, training=True), tf.constant([1, 2]),
                                 xi=1e-6, epsilon=10.0, method="original").numpy()
    np.testing.assert_allclose(np.sqrt((r**2).sum(axis=(1, 2))), 10.0, rtol=1e-4)
    loss = vat_loss(model, x, model(x, training=True), tf.constant([1, 2]), 1e-6, 10.0,
                    method="original")
    assert np.isfinite(float(loss)) and float(loss) > 0


def test_unknown_power_method_is_refused():
    model, x = tiny_net(), images()
    with pytest.raises(ValueError, match=r"unknown VAT power method 'taylor'.*'exact'"):
        adversarial_perturbation(model, x, x, tf.constant([1, 2]), 1e-6, 1.0, method="taylor")
    with pytest.raises(ValueError, match=r"unknown VAT power_method 'taylor'"):
        S.resolve(S.TrainSettings(method="vat", vat=S.VATSettings(power_method="taylor")))


@pytest.mark.slow
def test_exact_direction_holds_under_mixed_bfloat16():
    """bfloat16 products (8-bit mantissa) against the float32 direction of the same weights."""
    keras.utils.set_random_seed(0)
    model = tiny_net()
    keras.mixed_precision.set_global_policy("mixed_bfloat16")
    try:
        low = tiny_net()
    finally:
        keras.mixed_precision.set_global_policy("float32")
    for target, source in zip(low.weights, model.weights):
        target.assign(source)
    x, seed = images(2, 16), tf.constant([3, 1])
    r32 = adversarial_perturbation(model, x, model(x, training=True), seed, 1e-6, 1.0)
    r16 = adversarial_perturbation(low, x, low(x, training=True), seed, 1e-6, 1.0)
    assert r16.dtype == tf.float32
    assert cosine(r16.numpy(), r32.numpy()) >= 0.95


def test_checkpoints_of_plain_keras_dropout_models_still_restore(monkeypatch, tmp_path):
    """A model saved with keras.layers.Dropout (no dropout seed) restores into today's model."""
    monkeypatch.setattr(dau_net, "SeededDropout",
                        lambda rate, seed, index, name: keras.layers.Dropout(rate, name=name))
    keras.utils.set_random_seed(5)
    old = tiny_net(dropout=0.1)
    assert not any(isinstance(layer, SeededDropout) for layer in old.layers)
    tf.train.Checkpoint(model=old).save(str(tmp_path / "ckpt"))
    monkeypatch.undo()
    new = tiny_net(dropout=0.1)
    assert any(isinstance(layer, SeededDropout) for layer in new.layers)
    restore_weights(new, str(tmp_path))
    assert [w.path for w in new.weights] == [w.path for w in old.weights]
    for a, b in zip(new.weights, old.weights):
        np.testing.assert_array_equal(a.numpy(), b.numpy())
