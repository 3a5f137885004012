"""Building blocks of DAU-Net: activations (RLReLU and friends), the slope shared by RLReLUs, and
dropout whose masks can be fixed for a training step.

RLReLU (randomized leaky ReLU, Xu et al. 2015) is ``f(x) = relu(x) - a * relu(-x)``. During
training ``a = 1 / U(3, 8)``; at inference ``a = 1 / 5.5`` (docs/method.md section 3).

Two ways of drawing ``a`` in training are offered:

- ``"shared"`` (the original implementation): ONE value per training step, shared by every
  RLReLU of the network. The value lives in a single scalar ``tf.Variable`` per network
  (``RLReLUSlope``), created by ``build_dau_net`` and referenced by all its RLReLU layers. The
  training loop draws one value per step with ``draw_rlrelu_slope`` and sets it with
  ``set_rlrelu_slope`` on every network of the step (the student, and mean teacher's teacher)
  before calling them with ``training=True`` (``sample_rlrelu_slope`` does both for one
  network); every model call of that step (e.g. the several forward passes of VAT) then sees
  the same slope. The variable is a
  plain ``tf.Variable``, not a Keras weight: it is not trainable, is not part of
  ``model.weights`` / ``model.count_params()`` (so an EMA teacher or a weight copy ignores it),
  and is tracked by ``tf.train.Checkpoint`` / SavedModel like any other dependency. Until the
  first draw it holds the inference slope 1/5.5.
- ``"per_element"`` (Xu et al.'s definition): each element of each activation gets its own
  ``1 / U(3, 8)`` in every training call; nothing to do in the training loop.

Dropout (``SeededDropout``): a Keras ``Dropout`` whose masks can be tied to a seed. One
``DropoutSeed`` per network, created by ``build_dau_net`` and referenced by all its dropout layers,
holds an int32 (2,) seed and whether it is in use. Until ``set_dropout_seed`` is first called,
every training call draws fresh masks from the layer's own Keras ``SeedGenerator`` (Keras'
behaviour). After it, every training call uses the masks of that seed (stateless, the seed folded
with the layer's index and, under ``tf.distribute``, with the replica id, so replicas draw
different masks), until it is called again: all forward passes of one step (VAT's clean, power
iteration and adversarial passes) then share their masks. Unlike the RLReLU slope, the holder is
not a dependency of the model, so model checkpoints and saved model directories keep the
variables they had (``ssl_pose.run_dir.load_model`` reads older ones); the training loop
checkpoints it beside the model (``dropout_seed_variables``). A mask takes 16 random bits per
element rather than Keras' float (``stateless_dropout``), half the random numbers, so the drop
probability is the rate rounded up to a multiple of 2**-16.

Leaky ReLU (Table 2's "+ lrelu") uses the fixed slope 0.2, the default of TF1's
``tf.nn.leaky_relu`` that the original code would have used (the paper gives no value).
"""
from __future__ import annotations

import math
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


@tf.function(jit_compile=True, autograph=False, reduce_retracing=True)
def _leaky_relu(x, a):
    """``max(x, a * x)`` for a slope tensor ``a`` in (0, 1) (a scalar or x's shape): equal, bit
    for bit, to ``relu(x) - a * relu(-x)``, in one XLA-compiled pass and one for its gradient."""
    return tf.maximum(x, a * x)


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
            return tf.nn.leaky_relu(inputs, alpha=RLRELU_INFERENCE_SLOPE)
        if self.mode == "shared":
            a = tf.cast(self.slope.value, inputs.dtype)
        else:
            u = keras.random.uniform(
                tf.shape(inputs), RLRELU_LOWER, RLRELU_UPPER, seed=self.seed_generator
            )
            a = tf.cast(1.0 / u, inputs.dtype)
        return _leaky_relu(inputs, a)

    def compute_output_shape(self, input_shape):
        return input_shape

    def get_config(self):
        return {**super().get_config(), "mode": self.mode}


class DropoutSeed:
    """The dropout seed shared by the ``SeededDropout`` layers of one network (module docstring).

    Holds ``seed``, an int32 (2,) ``tf.Variable``, and ``active``, a bool scalar ``tf.Variable``
    (False until ``assign`` is first called). A plain object rather than a ``tf.Module`` so that
    a model referencing it does not track (and checkpoint) its variables. Create it inside the
    ``tf.distribute`` strategy's scope of its model; an assignment in replica context keeps the
    first replica's value (the layers fold in the replica id).
    """

    def __init__(self, name: str = "dropout_seed"):
        sync = dict(trainable=False, synchronization=tf.VariableSynchronization.ON_WRITE,
                    aggregation=tf.VariableAggregation.ONLY_FIRST_REPLICA)
        self.seed = tf.Variable(tf.zeros([2], tf.int32), name=f"{name}_value", **sync)
        self.active = tf.Variable(False, name=f"{name}_active", **sync)

    @property
    def variables(self) -> list:
        """The holder's two variables (for a training checkpoint)."""
        return [self.seed, self.active]

    def assign(self, seed) -> None:
        """Uses int32 (2,) ``seed`` for every following training call of the network."""
        self.seed.assign(tf.cast(seed, tf.int32))
        self.active.assign(True)

    def layer_seed(self, index: int) -> tf.Tensor:
        """The int32 (2,) stateless seed of the dropout layer ``index`` on this replica."""
        seed = tf.random.experimental.stateless_fold_in(self.seed, index)
        context = tf.distribute.get_replica_context()
        replica = 0 if context is None else context.replica_id_in_sync_group
        return tf.random.experimental.stateless_fold_in(seed, replica)


DROPOUT_BITS = 16


def dropout_threshold(rate: float) -> int:
    """The least 16-bit draw that keeps a unit: ``ceil(rate * 2**16)``, at most ``2**16 - 1``, so
    a unit is dropped with probability ``threshold / 2**16``, within 2**-16 of ``rate``. Raises
    ValueError unless ``rate`` is in [0, 1)."""
    levels = 2**DROPOUT_BITS
    if not 0.0 <= rate < 1.0:
        raise ValueError(f"dropout rate must be in [0, 1), got {rate!r}")
    return min(math.ceil(rate * levels), levels - 1)


def stateless_dropout(inputs: tf.Tensor, rate: float, seed) -> tf.Tensor:
    """Inverted dropout of ``inputs`` (any shape) with the masks of stateless ``seed`` (int32 (2,)).

    Each element draws 16 random bits (half of one 32-bit Philox output, so half the random
    numbers of ``tf.nn.experimental.stateless_dropout``, which draws a float per element), is
    kept when they are at least ``dropout_threshold(rate)``, and is then scaled by
    ``1 / (1 - rate)``, as in Keras. Output dtype = input dtype.
    """
    threshold = dropout_threshold(rate)
    if threshold == 0:
        return inputs
    count = tf.size(inputs)
    words = tf.random.stateless_uniform([(count + 1) // 2], seed, minval=None, maxval=None,
                                        dtype=tf.uint32)
    bits = tf.reshape(tf.bitcast(words, tf.uint16), [-1])[:count]
    keep = tf.reshape(bits, tf.shape(inputs)) >= tf.constant(threshold, tf.uint16)
    scaled = inputs * tf.cast(1.0 / (1.0 - rate), inputs.dtype)
    return tf.where(keep, scaled, tf.zeros_like(inputs))


class SeededDropout(keras.layers.Dropout):
    """Keras ``Dropout`` whose masks (``stateless_dropout``: 16 random bits per element) follow
    ``dropout_seed`` when it is active (module docstring), otherwise the next seed of the layer's
    own Keras ``SeedGenerator`` (which advances on every training call, seeded or not).

    Args:
      rate: fraction of the input units dropped, in (0, 1).
      dropout_seed: the network's ``DropoutSeed`` (a layer built without one gets its own).
      index: this layer's index among the network's dropout layers (distinct masks per layer).
    The weights and the checkpointed state are those of ``keras.layers.Dropout``.
    """

    def __init__(self, rate: float, dropout_seed: DropoutSeed | None = None, index: int = 0,
                 **kwargs):
        dropout_threshold(rate)
        super().__init__(rate, **kwargs)
        self.dropout_seed = dropout_seed if dropout_seed is not None else DropoutSeed()
        self.index = index

    def call(self, inputs, training=False):
        if not training or not self.rate:
            return inputs
        # A select, not tf.cond: forward-mode autodiff (VAT) cannot go through a cond. `own` is
        # the seed Keras' Dropout would use.
        own = tf.cast(tf.math.floormod(self.seed_generator.next(), tf.int32.max - 1), tf.int32)
        seed = tf.where(self.dropout_seed.active, self.dropout_seed.layer_seed(self.index), own)
        return stateless_dropout(inputs, self.rate, seed)

    def get_config(self):
        return {**super().get_config(), "index": self.index}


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


def _all_layers(model: keras.Model):
    """Every layer of ``model``, nested models' layers included."""
    stack = list(model.layers)
    while stack:
        layer = stack.pop()
        yield layer
        stack.extend(getattr(layer, "layers", ()))


def _distinct(objects) -> list:
    """``objects`` without repeats (by identity), in first-seen order."""
    return list({id(o): o for o in objects}.values())


def rlrelu_slopes(model: keras.Model) -> list[RLReLUSlope]:
    """The distinct ``RLReLUSlope`` objects of the RLReLU layers of ``model`` (nested too)."""
    return _distinct(layer.slope for layer in _all_layers(model)
                     if isinstance(layer, RLReLU) and layer.slope is not None)


def set_rlrelu_slope(model: keras.Model, value) -> None:
    """Sets the shared training slope ``a`` of every RLReLU of ``model`` to ``value``.

    Works eagerly and inside ``tf.function``. A no-op for models without shared-mode RLReLUs
    (relu, lrelu, per-element RLReLU), so a training loop may call it unconditionally.
    """
    for slope in rlrelu_slopes(model):
        slope.assign(value)


def draw_rlrelu_slope(rng: tf.random.Generator | None = None) -> tf.Tensor:
    """One training slope ``a = 1 / U(3, 8)``, a float32 scalar tensor, from ``rng`` (a
    ``tf.random.Generator``; the global TF RNG when None)."""
    u = (tf.random.uniform if rng is None else rng.uniform)([], RLRELU_LOWER, RLRELU_UPPER)
    return 1.0 / u


def sample_rlrelu_slope(model: keras.Model, rng: tf.random.Generator | None = None):
    """Draws one slope (``draw_rlrelu_slope``) and sets it for every shared RLReLU of ``model``.

    Call once per training step, before the forward passes of that step. Returns the drawn
    slope, or None when the model has no shared-mode RLReLU (then nothing is drawn).
    """
    if not rlrelu_slopes(model):
        return None
    value = draw_rlrelu_slope(rng)
    set_rlrelu_slope(model, value)
    return value


def dropout_seeds(model: keras.Model) -> list[DropoutSeed]:
    """The distinct ``DropoutSeed`` objects of the ``SeededDropout`` layers of ``model``."""
    return _distinct(layer.dropout_seed for layer in _all_layers(model)
                     if isinstance(layer, SeededDropout))


def set_dropout_seed(model: keras.Model, seed) -> None:
    """From now on, every training-mode call of ``model`` uses the dropout masks of ``seed``.

    ``seed``: int32 (2,) tensor (a stateless seed). Works eagerly and inside ``tf.function``
    (also in a ``tf.distribute`` replica context, where the first replica's seed is kept and
    each replica folds in its id). Call it again for new masks. A no-op for a model without
    ``SeededDropout`` layers (dropout 0, other architectures).
    """
    for holder in dropout_seeds(model):
        holder.assign(seed)


def dropout_seed_variables(model: keras.Model) -> list[tf.Variable]:
    """The variables of ``model``'s dropout seeds, to checkpoint beside the model."""
    return [v for holder in dropout_seeds(model) for v in holder.variables]
