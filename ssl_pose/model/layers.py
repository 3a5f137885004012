"""Building blocks of DAU-Net: activations (RLReLU and friends) and the slope shared by RLReLUs.

RLReLU (randomized leaky ReLU, Xu et al. 2015) is ``f(x) = relu(x) - a * relu(-x)``. During
training ``a = 1 / U(3, 8)``; at inference ``a = 1 / 5.5`` (REFERENCE.md section 3).

Two ways of drawing ``a`` in training are offered:

- ``"shared"`` (the original implementation): ONE value per training step, shared by every
  RLReLU of the network. The value lives in a single scalar ``tf.Variable`` per network
  (``RLReLUSlope``), created by ``build_dau_net`` and referenced by all its RLReLU layers. The
  training loop draws it once per step with ``sample_rlrelu_slope`` (or sets it with
  ``set_rlrelu_slope``) before calling the model with ``training=True``; every model call of
  that step (e.g. the several forward passes of VAT) then sees the same slope. The variable is a
  plain ``tf.Variable``, not a Keras weight: it is not trainable, is not part of
  ``model.weights`` / ``model.count_params()`` (so an EMA teacher or a weight copy ignores it),
  and is tracked by ``tf.train.Checkpoint`` / SavedModel like any other dependency. Until the
  first draw it holds the inference slope 1/5.5.
- ``"per_element"`` (Xu et al.'s definition): each element of each activation gets its own
  ``1 / U(3, 8)`` in every training call; nothing to do in the training loop.

Leaky ReLU (Table 2's "+ lrelu") uses the fixed slope 0.2, the default of TF1's
``tf.nn.leaky_relu`` that the original code would have used (the paper gives no value).
"""
from __future__ import annotations

import numbers

import keras
import tensorflow as tf

RLRELU_LOWER = 3.0
RLRELU_UPPER = 8.0
RLRELU_INFERENCE_SLOPE = 1.0 / 5.5
LRELU_SLOPE = 0.2

ACTIVATIONS = ("relu", "lrelu", "rlrelu")
RLRELU_MODES = ("shared", "per_element")
_DOC = "see README.md"


def check_int(name: str, value, minimum: int) -> None:
    """Raises ValueError naming ``name`` unless ``value`` is an integer (not bool) >= minimum."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r} ({_DOC})")


def check_input_size(height, width, depth: int) -> None:
    """Raises ValueError unless ``height`` and ``width`` (network-input pixels) suit ``depth``.

    Both must be positive integers divisible by ``2**(depth-1)`` (the max-pools halve the size
    ``depth - 1`` times and the transposed convs must restore the skip sizes exactly).
    """
    check_int("depth", depth, 2)
    factor = 2 ** (depth - 1)
    for name, value in (("height", height), ("width", width)):
        check_int(f"input {name}", value, 1)
    if height % factor or width % factor:
        raise ValueError(
            f"input size {height}x{width} (height x width) is not divisible by "
            f"{factor} = 2**(depth-1) for depth {depth}; expected multiples of {factor} ({_DOC})")


class InputSizeCheck(keras.layers.Layer):
    """Identity that applies ``check_input_size`` to the static H, W of its input, if known."""

    def __init__(self, depth: int, **kwargs):
        super().__init__(**kwargs)
        self.depth = depth

    def call(self, inputs):
        height, width = inputs.shape[1], inputs.shape[2]
        if height is not None and width is not None:
            check_input_size(height, width, self.depth)
        return inputs

    def compute_output_shape(self, input_shape):
        return input_shape

    def get_config(self):
        return {**super().get_config(), "depth": self.depth}


class RLReLUSlope(tf.Module):
    """The training-time RLReLU slope ``a`` shared by every RLReLU layer of one network.

    Holds one float32 scalar ``tf.Variable`` (``value``), initialised to the inference slope
    1/5.5. Under a ``tf.distribute`` strategy the first replica's draw is used by all replicas.
    """

    def __init__(self, name: str = "rlrelu_slope"):
        super().__init__(name=name)
        self.value = tf.Variable(
            RLRELU_INFERENCE_SLOPE,
            dtype=tf.float32,
            trainable=False,
            name=name,
            synchronization=tf.VariableSynchronization.ON_WRITE,
            aggregation=tf.VariableAggregation.ONLY_FIRST_REPLICA,
        )

    def assign(self, value) -> tf.Tensor:
        """Sets the slope to ``value`` (a float scalar); returns the assigned value."""
        return self.value.assign(tf.cast(value, tf.float32))

    def sample(self, rng: tf.random.Generator | None = None) -> tf.Tensor:
        """Draws ``a = 1 / U(3, 8)`` from ``rng`` (global RNG when None); stores and returns it."""
        if rng is None:
            u = tf.random.uniform([], RLRELU_LOWER, RLRELU_UPPER)
        else:
            u = rng.uniform([], RLRELU_LOWER, RLRELU_UPPER)
        return self.assign(1.0 / u)


class RLReLU(keras.layers.Layer):
    """Randomized leaky ReLU ``relu(x) - a * relu(-x)`` (module docstring for the modes).

    Args:
      mode: "shared" reads ``a`` from ``slope`` in training; "per_element" draws it per element.
      slope: the network's ``RLReLUSlope`` ("shared" mode only). A layer built without one gets
        its own.
      seed: seed of the per-element draws (None: random).
    Inference (``training`` false or None) always uses ``a = 1/5.5``. Output dtype = input dtype.
    """

    def __init__(self, mode: str = "shared", slope: RLReLUSlope | None = None, seed=None,
                 **kwargs):
        super().__init__(**kwargs)
        if mode not in RLRELU_MODES:
            raise ValueError(f"unknown rlrelu_mode {mode!r}; expected one of {RLRELU_MODES}")
        self.mode = mode
        if mode == "shared":
            self.slope = slope if slope is not None else RLReLUSlope()
        else:
            self.slope = None
            self.seed_generator = keras.random.SeedGenerator(seed)

    def call(self, inputs, training=None):
        if not training:
            a = tf.constant(RLRELU_INFERENCE_SLOPE, dtype=inputs.dtype)
        elif self.mode == "shared":
            a = tf.cast(self.slope.value, inputs.dtype)
        else:
            u = keras.random.uniform(
                tf.shape(inputs), RLRELU_LOWER, RLRELU_UPPER, seed=self.seed_generator
            )
            a = tf.cast(1.0 / u, inputs.dtype)
        return tf.nn.relu(inputs) - a * tf.nn.relu(-inputs)

    def compute_output_shape(self, input_shape):
        return input_shape

    def get_config(self):
        return {**super().get_config(), "mode": self.mode}


def make_activation(kind: str, name: str, slope: RLReLUSlope | None = None,
                    rlrelu_mode: str = "shared") -> keras.layers.Layer:
    """A Keras activation layer named ``name``: "relu", "lrelu" (slope 0.2) or "rlrelu"."""
    if kind == "relu":
        return keras.layers.ReLU(name=name)
    if kind == "lrelu":
        return keras.layers.LeakyReLU(negative_slope=LRELU_SLOPE, name=name)
    if kind == "rlrelu":
        return RLReLU(mode=rlrelu_mode, slope=slope, name=name)
    raise ValueError(f"unknown activation {kind!r}; expected one of {ACTIVATIONS}")


def rlrelu_slopes(model: keras.Model) -> list[RLReLUSlope]:
    """The distinct ``RLReLUSlope`` objects of the RLReLU layers of ``model`` (nested too)."""
    found: dict[int, RLReLUSlope] = {}
    stack = list(model.layers)
    while stack:
        layer = stack.pop()
        if isinstance(layer, RLReLU) and layer.slope is not None:
            found.setdefault(id(layer.slope), layer.slope)
        stack.extend(getattr(layer, "layers", ()))
    return list(found.values())


def set_rlrelu_slope(model: keras.Model, value) -> None:
    """Sets the shared training slope ``a`` of every RLReLU of ``model`` to ``value``.

    Works eagerly and inside ``tf.function``. A no-op for models without shared-mode RLReLUs
    (relu, lrelu, per-element RLReLU), so a training loop may call it unconditionally.
    """
    for slope in rlrelu_slopes(model):
        slope.assign(value)


def sample_rlrelu_slope(model: keras.Model, rng: tf.random.Generator | None = None):
    """Draws one ``a = 1 / U(3, 8)`` and sets it for every shared RLReLU of ``model``.

    Call once per training step, before the forward passes of that step. ``rng`` is a
    ``tf.random.Generator`` (the global TF RNG when None). Returns the drawn slope (float32
    scalar tensor), or None when the model has no shared-mode RLReLU (then nothing is drawn).
    """
    slopes = rlrelu_slopes(model)
    if not slopes:
        return None
    value = slopes[0].sample(rng)
    for slope in slopes[1:]:
        slope.assign(value)
    return value
