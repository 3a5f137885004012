"""Virtual adversarial training (Miyato et al. 2018) as the paper defines it.

Per step, with f the student in training mode and x every sample of the batch:

1. d ~ N(0, I) of the input's shape, u = normalize(d);
2. power iteration(s): the direction of steepest growth of the distance
   D(r) = MSE(f(x), f(x + r)), f(x) held constant. For the MSE distance the Hessian of D at
   r = 0 is (2 / n) J^T J, J the network's input Jacobian at x and n the output size, so one
   power iteration is u <- normalize(J^T J u), and several repeat it;
3. r_adv = eps * u;
4. loss_vat = MSE(stop_grad(f(x)), f(x + r_adv)), the mean over all samples;
5. total = supervised + loss_vat (no ramp-up), eps in {0.1, 1, 10} (the paper, Table 7).

Power methods (``VATSettings.power_method``):

- ``"exact"`` (default): J^T J u from one forward-mode product J u
  (``tf.autodiff.ForwardAccumulator``) and one backward product J^T (J u) per iteration. The
  backward product goes through the clean pass f(x) (the training step's own, recorded by a
  gradient tape that watches x), not through the forward-mode pass: there it would also
  differentiate the tangents computed in the XLA-compiled layers, and cost about one more pass
  of the network. It needs no xi, so ``xi`` is ignored.
- ``"original"``: the finite difference of the original code and Miyato et al.'s,
  g = grad_r D(r) at r = xi * u, xi = 1e-6, u <- normalize(g). With unit-norm slices the
  per-pixel step is about xi / sqrt(H W), below float32's spacing for inputs in [-1, 1], so
  x + r == x for most pixels and g is mostly rounding noise; under bfloat16 / float16 the step
  is lost entirely. Kept to measure the difference.

Dropout and RLReLU: f(x) is the same training-mode pass that gives the supervised loss. With
``"exact"``, every pass of a step (clean, power iteration(s), adversarial) shares the step's
dropout masks (the loop's ``set_dropout_seed``) and RLReLU slope, so the direction is that of one
fixed function f. With ``"original"``, as in Miyato et al.'s training graph, every pass after
the clean one draws its own dropout masks (the model's dropout seed is set anew, from the step's
seed, before each), so g also follows the difference between masks; the slope stays shared.
The published vat.py did not run, compared against the labels instead of f(x), and built its
perturbed branches with fresh weights: not reproduced.

Our reading of ``normalize()`` (the original code: max, then L2 normalisation): per sample and
per input channel, divide by the maximum absolute value over H, W, then by the L2 norm over H,
W. So every (sample, channel) slice of ``normalize(d)`` has unit L2 norm over the image plane
and ``r_adv`` has norm ``eps`` per slice. With several input channels the iteration is therefore
a power iteration with a per-channel normalisation (with one channel, the plain power method on
each sample's J^T J). A slice that is all zero stays zero (``divide_no_nan``), so an all-zero
direction (a network that ignores its input) gives ``r_adv = 0`` rather than NaN. Miyato et
al.'s code instead adds 1e-12 to the maximum and 1e-6 under the square root; those constants
shrink the perturbation below ``eps`` whenever the gradient is small, so they are not used. The
first division rescales a tiny gradient before it is squared, which keeps it away from
underflow.

Precision: under a mixed policy the products run in the network's compute dtype; the tangent,
the direction and r_adv are float32.
"""
from __future__ import annotations

import tensorflow as tf

from ssl_pose.model import set_dropout_seed
from ssl_pose.training import methods
from ssl_pose.training.settings import VAT_EXACT, VAT_ORIGINAL, VAT_POWER_METHODS
from ssl_pose.training.task import TOTAL, Task, batch_mean, per_sample_mse


def normalize(d: tf.Tensor) -> tf.Tensor:
    """Per sample and channel: ``d / (max|d| over H, W)``, then ``/ L2 norm over H, W``.

    (B, H, W, C) float -> same shape, float32; each (b, :, :, c) slice has L2 norm 1 (an
    all-zero slice stays zero).
    """
    d = tf.cast(d, tf.float32)
    d = tf.math.divide_no_nan(d, tf.reduce_max(tf.abs(d), axis=[1, 2], keepdims=True))
    return tf.math.divide_no_nan(d, tf.norm(d, axis=[1, 2], keepdims=True))


@tf.function(autograph=False)
def jacobian_vector_product(model, images, u) -> tf.Tensor:
    """``J u`` for J the input Jacobian of ``model`` (training mode) at ``images``.

    ``images`` and ``u`` are float32 (B, H, W, C); returns float32 (B, H, W, K), without
    gradient. The model's dropout masks and RLReLU slope must be fixed for the call
    (``set_dropout_seed``). Always a graph (inlined in the training step's): executed eagerly,
    TensorFlow's tape fails on a forward-mode product through a ``tf.function`` the model
    calls more than once, as its XLA-compiled layers are (``ssl_pose.model.group_norm``).
    """
    with tf.autodiff.ForwardAccumulator(images, u) as accumulator:
        outputs = tf.cast(model(images, training=True), tf.float32)
    return tf.stop_gradient(accumulator.jvp(outputs))


def tape_transpose(tape: tf.GradientTape, outputs, images):
    """``v -> J^T v`` (float32 of ``images``' shape) for ``outputs`` = f(``images``), a pass
    ``tape`` recorded while it watched ``images``. ``tape`` must be persistent to be asked more
    than once (several power iterations)."""
    return lambda v: tf.cast(tape.gradient(outputs, images, output_gradients=v), tf.float32)


def _transpose_of_a_new_pass(model, images, power_iterations: int):
    """``tape_transpose`` of a training-mode pass of its own over ``images``."""
    with tf.GradientTape(persistent=power_iterations > 1) as tape:
        tape.watch(images)
        outputs = tf.cast(model(images, training=True), tf.float32)
    return tape_transpose(tape, outputs, images)


def _redraw_dropout(model, seed, pass_index: int) -> None:
    """The original method's own dropout masks for VAT pass ``pass_index`` (1, 2, ...)."""
    set_dropout_seed(model, tf.random.experimental.stateless_fold_in(seed, pass_index))


def finite_difference_gradient(model, images, clean, u, xi: float) -> tf.Tensor:
    """``grad_r sum_b MSE_b(clean, f(images + r))`` at ``r = xi * u`` (the original method).

    All float32 (B, H, W, C) but ``clean``, the float32 (B, H, W, K) held-constant f(images).
    """
    with tf.GradientTape() as tape:
        step = xi * u
        tape.watch(step)
        perturbed = tf.cast(model(images + step, training=True), tf.float32)
        distance = tf.reduce_sum(per_sample_mse(clean, perturbed))
    return tape.gradient(distance, step)


def check_power_method(method: str) -> None:
    """Raises ValueError naming ``method`` unless it is one of ``VAT_POWER_METHODS``."""
    if method not in VAT_POWER_METHODS:
        raise ValueError(f"unknown VAT power method {method!r}; expected one of "
                         f"{VAT_POWER_METHODS} (see README.md, 'Training')")


def adversarial_perturbation(model, images, clean, seed, xi: float, epsilon: float,
                             power_iterations: int = 1, method: str = VAT_EXACT,
                             transpose=None) -> tf.Tensor:
    """``r_adv = eps * u`` after ``power_iterations`` power iterations (paper: 1).

    Args:
      model: the student, called with ``training=True``.
      images: (B, H, W, C) float inputs x.
      clean: f(images), (B, H, W, K), held constant (used by the "original" method only).
      seed: int32 (2,) seed of the stateless draw of d ~ N(0, I) (and, for "original", of
        each pass's dropout masks).
      xi: finite-difference step of the "original" method; ignored by "exact".
      epsilon: L2 norm of each (sample, channel) slice of r_adv.
      method: "exact" (J^T J u by a jvp and a vjp) or "original" (module docstring).
      transpose: for "exact", ``v -> J^T v`` of the pass that gave ``clean`` (``tape_transpose``
        of its tape, the float32 ``images`` watched), which spares a pass of the network; None:
        a pass of its own. Ignored by "original".
    Returns:
      float32 of ``images``' shape, without gradient to the model.
    """
    check_power_method(method)
    images = tf.cast(images, tf.float32)
    clean = tf.stop_gradient(tf.cast(clean, tf.float32))
    u = normalize(tf.random.stateless_normal(tf.shape(images), seed=seed))
    if method == VAT_EXACT and transpose is None:
        transpose = _transpose_of_a_new_pass(model, images, power_iterations)
    for i in range(power_iterations):
        if method == VAT_EXACT:
            u = normalize(transpose(jacobian_vector_product(model, images, u)))
        else:
            _redraw_dropout(model, seed, i + 1)
            u = normalize(finite_difference_gradient(model, images, clean, u, xi))
    return tf.stop_gradient(epsilon * u)


def vat_loss(model, images, clean, seed, xi: float, epsilon: float,
             power_iterations: int = 1, method: str = VAT_EXACT, transpose=None) -> tf.Tensor:
    """This replica's share of mean over samples of MSE(stop_grad(f(x)), f(x + r_adv)).

    Arguments as for ``adversarial_perturbation``; the adversarial pass shares the dropout masks
    of the power iterations ("exact") or draws its own ("original").
    """
    r_adv = adversarial_perturbation(model, images, clean, seed, xi, epsilon, power_iterations,
                                     method, transpose)
    if method == VAT_ORIGINAL:
        _redraw_dropout(model, seed, power_iterations + 1)
    adversarial = tf.cast(model(tf.cast(images, tf.float32) + r_adv, training=True), tf.float32)
    return batch_mean(per_sample_mse(tf.stop_gradient(clean), adversarial))


class VATTask(Task):
    method = methods.get(methods.VAT)

    def compute_losses(self, model, batch, step, seed):
        # The clean pass, which gives the supervised loss, also gives the power iteration's
        # J^T: its tape watches the images.
        s = self.method_settings
        images = tf.cast(batch["image"], tf.float32)
        with tf.GradientTape(persistent=s.power_iterations > 1) as image_tape:
            image_tape.watch(images)
            predictions = tf.cast(model(images, training=True), tf.float32)
        supervised = self.supervised_loss(predictions, batch)
        loss_vat = vat_loss(model, images, predictions, seed, s.xi, s.epsilon,
                            s.power_iterations, s.power_method,
                            tape_transpose(image_tape, predictions, images))
        total = supervised + loss_vat
        return {"supervised": supervised, "vat": loss_vat, TOTAL: total}, predictions
