"""Virtual adversarial training (Miyato et al. 2018) as the paper defines it (REFERENCE.md 6).

Per step, with f the student in training mode and x every sample of the batch:

1. d ~ N(0, I) of the input's shape;
2. one power iteration: g = grad_d MSE(f(x), f(x + xi * normalize(d))), xi = 1e-6, with f(x)
   held constant;
3. r_adv = eps * normalize(g);
4. loss_vat = MSE(stop_grad(f(x)), f(x + r_adv)), the mean over all samples;
5. total = supervised + loss_vat (no ramp-up), eps in {0.1, 1, 10}.

Our reading of ``normalize()``: per sample and per input channel, divide by the maximum absolute
value over H, W, then by the L2 norm over H, W. So every (sample, channel) slice of
``normalize(d)`` has unit L2 norm over the image plane and ``r_adv`` has norm ``eps`` per slice.
A slice that is all zero stays zero (``divide_no_nan``), so an all-zero gradient (a network that
ignores its input) gives ``r_adv = 0`` rather than NaN. Miyato et al.'s code instead adds 1e-12 to
the maximum and 1e-6 under the square root; those constants shrink the perturbation below
``eps`` whenever the gradient is small (it is of order xi), so they are not used. The first
division rescales the tiny gradient before it is squared, which keeps it away from underflow.
The gradient is taken with respect to the perturbation ``xi * normalize(d)``, as in Miyato et
al.'s code (the same direction as with respect to d up to the Jacobian of normalize).

f(x) is the same training-mode forward pass that gives the supervised loss; all passes of a
step share the step's RLReLU slope (one draw per step) and each has its own dropout mask, as in
Miyato et al.'s training graph. The published vat.py did not run, compared against the labels
instead of f(x), and built its perturbed branches with fresh weights: not reproduced.

Precision: the power iteration's perturbation (per-pixel size about xi / sqrt(H W)) is far
below the resolution of bfloat16 / float16 inputs, so under a mixed policy it is lost when the
network casts its input and the direction comes from the dropout difference between the passes
alone. Train VAT in float32 (the default) to follow the paper.
"""
from __future__ import annotations

import tensorflow as tf

from ssl_pose.training.task import TOTAL, Task, batch_mean, per_sample_mse


def normalize(d: tf.Tensor) -> tf.Tensor:
    """Per sample and channel: ``d / (max|d| over H, W)``, then ``/ L2 norm over H, W``.

    (B, H, W, C) float -> same shape, float32; each (b, :, :, c) slice has L2 norm 1 (an
    all-zero slice stays zero).
    """
    d = tf.cast(d, tf.float32)
    d = tf.math.divide_no_nan(d, tf.reduce_max(tf.abs(d), axis=[1, 2], keepdims=True))
    return tf.math.divide_no_nan(d, tf.norm(d, axis=[1, 2], keepdims=True))


def adversarial_perturbation(model, images, clean, seed, xi: float, epsilon: float,
                             power_iterations: int = 1) -> tf.Tensor:
    """``r_adv = eps * normalize(g)`` after ``power_iterations`` power iterations (paper: 1).

    ``clean`` is f(images), held constant; ``seed`` an int32 (2,) seed of the stateless draw of
    d ~ N(0, I). Returns float32 of ``images``' shape, without gradient to the model.
    """
    images = tf.cast(images, tf.float32)
    clean = tf.stop_gradient(tf.cast(clean, tf.float32))
    d = tf.random.stateless_normal(tf.shape(images), seed=seed)
    for _ in range(power_iterations):
        with tf.GradientTape() as tape:
            step = xi * normalize(d)
            tape.watch(step)
            perturbed = tf.cast(model(images + step, training=True), tf.float32)
            distance = tf.reduce_sum(per_sample_mse(clean, perturbed))
        d = tape.gradient(distance, step)
    return tf.stop_gradient(epsilon * normalize(d))


def vat_loss(model, images, clean, seed, xi: float, epsilon: float,
             power_iterations: int = 1) -> tf.Tensor:
    """This replica's share of mean over samples of MSE(stop_grad(f(x)), f(x + r_adv))."""
    r_adv = adversarial_perturbation(model, images, clean, seed, xi, epsilon, power_iterations)
    adversarial = tf.cast(model(tf.cast(images, tf.float32) + r_adv, training=True), tf.float32)
    return batch_mean(per_sample_mse(tf.stop_gradient(clean), adversarial))


class VATTask(Task):
    name = "vat"

    def compute_losses(self, model, batch, step, seed):
        predictions = tf.cast(model(batch["image"], training=True), tf.float32)
        supervised = self.supervised_loss(predictions, batch)
        s = self.settings.vat
        loss_vat = vat_loss(model, batch["image"], predictions, seed, s.xi, s.epsilon,
                            s.power_iterations)
        total = supervised + loss_vat
        return {"supervised": supervised, "vat": loss_vat, TOTAL: total}, predictions
