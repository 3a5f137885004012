"""DAU-Net-<base features>-<depth>: the attention U-Net of the paper (docs/method.md section 3).

Layout ("depth" = number of resolution levels, so ``depth - 1`` max-pools, as in the original
code; the paper's text says 3 downsamplings, but its 2.1M parameter count is the code's):

- down level l (f = base * 2**l): twice [3x3 conv SAME with bias -> dropout -> group norm
  (``GroupNorm``, Keras' layer computed by one XLA function) -> activation], then a 2x2
  max-pool (SAME) after every level but the last;
- up level l = depth-2 .. 0 (f = base * 2**(l+1)): 2x2 transposed conv, stride 2, VALID, with
  bias, f -> f/2 -> activation (no norm); concat [skip of down level l, upsampled]; attention
  gate on the concat (3x3 conv to base ch -> act -> dropout -> 3x3 conv to round(sqrt(base)) ch
  -> act -> dropout -> 1x1 conv to 1 ch -> sigmoid; no norm) multiplying every channel of the
  concat; then twice [3x3 conv (f -> f/2, f/2 -> f/2) -> dropout -> group norm -> activation];
- output: 1x1 conv with bias to ``num_outputs`` maps, no activation, always float32.

Every conv but the transposed ones is ``ssl_pose.model.conv.Conv2D``: Keras' layer, with its
filter gradient computed as one matrix product per tap.

The paper's figure caption says every deconvolution is followed by group norm; the original
code (and the published parameter count, 2,096,491 for DAU-Net-64-3 with 9 outputs) has none
after the transposed conv, and so neither has this model.

Layer names are stable and readable, ``<block>.<layer>`` (Keras forbids "/" in names):
``down_{l}.conv1|dropout1|norm1|act1|conv2|...|pool``, ``up_{l}.upconv|upconv_act|concat``,
``up_{l}.attention.conv1|act1|dropout1|conv2|act2|dropout2|conv3|gate``, ``up_{l}.attend``,
``up_{l}.conv1|norm1|...``, ``output``.

The model accepts (batch, H, W, 3) float inputs of any H, W divisible by ``2**(depth-1)``; its
input shape is (None, None, None, 3). Its first layer (``input_check``) raises the ValueError of
``check_input_size`` when it is called on a tensor whose H, W are static and unsuitable; with
dynamic H, W (e.g. a SavedModel signature) nothing is checked at run time, so call
``check_input_size`` wherever the input size is known (data pipeline, export).

Saving and loading a model directory (``model_config.json`` and checkpoints) is
``ssl_pose.run_dir``'s.
"""
from __future__ import annotations

import math
import numbers

import keras

from ssl_pose.model.conv import Conv2D
from ssl_pose.model.group_norm import GroupNorm
from ssl_pose.model.layers import (
    ACTIVATIONS,
    RLRELU_MODES,
    DropoutSeed,
    InputSizeCheck,
    RLReLUSlope,
    SeededDropout,
    check_int as _check_int,
    make_activation,
)

GROUP_NORM_MAX_GROUPS = 32
GROUP_NORM_EPSILON = 1e-6
BIAS_INIT = 0.1
_DOC = "see README.md"


def _validate(base_features, depth, num_outputs, dropout, activation, dilation, l2, rlrelu_mode):
    _check_int("base_features", base_features, 1)
    _check_int("depth", depth, 2)
    _check_int("num_outputs", num_outputs, 1)
    _check_int("dilation", dilation, 1)
    if activation not in ACTIVATIONS:
        raise ValueError(f"unknown activation {activation!r}; expected one of {ACTIVATIONS}")
    if rlrelu_mode not in RLRELU_MODES:
        raise ValueError(f"unknown rlrelu_mode {rlrelu_mode!r}; expected one of {RLRELU_MODES}")
    if not isinstance(dropout, numbers.Real) or not 0.0 <= dropout < 1.0:
        raise ValueError(f"dropout must be a rate in [0, 1), got {dropout!r} ({_DOC})")
    if not isinstance(l2, numbers.Real) or l2 < 0:
        raise ValueError(f"l2 must be a weight >= 0, got {l2!r} ({_DOC})")
    for level in range(depth):
        channels = base_features * 2**level
        if channels > GROUP_NORM_MAX_GROUPS and channels % GROUP_NORM_MAX_GROUPS:
            raise ValueError(
                f"base_features={base_features} gives {channels} channels at level {level}, "
                f"which {GROUP_NORM_MAX_GROUPS} group-norm groups do not divide; expected "
                f"channels <= {GROUP_NORM_MAX_GROUPS} or a multiple of it ({_DOC})")


def _he_truncated(features: int):
    """Truncated normal (re-draws beyond 2 stddev) with stddev sqrt(2 / (9 f))."""
    return keras.initializers.TruncatedNormal(stddev=math.sqrt(2.0 / (9.0 * features)))


class _Builder:
    """Holds the settings shared by all blocks while one network is built."""

    def __init__(self, base_features, dropout, attention, activation, dilation, l2,
                 rlrelu_mode):
        self.base = base_features
        self.attention = attention
        self.dropout = dropout
        self.activation = activation
        self.dilation = dilation
        self.rlrelu_mode = rlrelu_mode
        self.regularizer = keras.regularizers.L2(l2) if l2 > 0 else None
        self.slope = (RLReLUSlope() if activation == "rlrelu" and rlrelu_mode == "shared"
                      else None)
        self.dropout_seed = DropoutSeed()
        self.dropout_layers = 0

    def act(self, name):
        return make_activation(self.activation, name, self.slope, self.rlrelu_mode)

    def drop(self, x, name):
        """``SeededDropout`` (shared ``DropoutSeed``, next layer index) on ``x``; x if rate 0."""
        if not self.dropout:
            return x
        self.dropout_layers += 1
        return SeededDropout(self.dropout, self.dropout_seed, self.dropout_layers - 1,
                             name=name)(x)

    def main_conv(self, x, channels, init_features, name):
        return Conv2D(
            channels, 3, padding="same", dilation_rate=self.dilation,
            kernel_initializer=_he_truncated(init_features),
            bias_initializer=keras.initializers.Constant(BIAS_INIT),
            kernel_regularizer=self.regularizer, name=name)(x)

    def conv_block(self, x, channels, init_features, prefix):
        """Twice [3x3 conv -> dropout -> group norm -> activation]."""
        for i in (1, 2):
            x = self.main_conv(x, channels, init_features, f"{prefix}.conv{i}")
            x = self.drop(x, f"{prefix}.dropout{i}")
            x = GroupNorm(
                groups=min(GROUP_NORM_MAX_GROUPS, channels), epsilon=GROUP_NORM_EPSILON,
                name=f"{prefix}.norm{i}")(x)
            x = self.act(f"{prefix}.act{i}")(x)
        return x

    def attention_conv(self, x, channels, size, name):
        return Conv2D(
            channels, size, padding="same", kernel_initializer="glorot_uniform",
            bias_initializer="zeros", kernel_regularizer=self.regularizer, name=name)(x)

    def attention_gate(self, x, prefix):
        """The 1-channel sigmoid map of the gate on ``x``."""
        g = self.attention_conv(x, self.base, 3, f"{prefix}.conv1")
        g = self.drop(self.act(f"{prefix}.act1")(g), f"{prefix}.dropout1")
        g = self.attention_conv(g, round(math.sqrt(self.base)), 3, f"{prefix}.conv2")
        g = self.drop(self.act(f"{prefix}.act2")(g), f"{prefix}.dropout2")
        g = self.attention_conv(g, 1, 1, f"{prefix}.conv3")
        return keras.layers.Activation("sigmoid", name=f"{prefix}.gate")(g)

    def up_level(self, x, skip, level):
        features = self.base * 2 ** (level + 1)
        prefix = f"up_{level}"
        up = keras.layers.Conv2DTranspose(
            features // 2, 2, strides=2, padding="valid",
            kernel_initializer=_he_truncated(features),
            bias_initializer=keras.initializers.Constant(BIAS_INIT),
            kernel_regularizer=self.regularizer, name=f"{prefix}.upconv")(x)
        up = self.act(f"{prefix}.upconv_act")(up)
        x = keras.layers.Concatenate(name=f"{prefix}.concat")([skip, up])
        if self.attention:
            gate = self.attention_gate(x, f"{prefix}.attention")
            x = keras.layers.Multiply(name=f"{prefix}.attend")([x, gate])
        return self.conv_block(x, features // 2, features, prefix)


def build_dau_net(base_features: int = 64, depth: int = 3, num_outputs: int = 9,
                  dropout: float = 0.1, attention: bool = True, activation: str = "rlrelu",
                  dilation: int = 1, l2: float = 0.0, name: str | None = None,
                  rlrelu_mode: str = "shared") -> keras.Model:
    """Builds DAU-Net-<base_features>-<depth> (module docstring) as a Keras functional model.

    Args:
      base_features: channels of the first level (64 in the paper's final model, 32 for RMIT).
      depth: resolution levels (>= 2); ``depth - 1`` max-pools.
      num_outputs: output maps (9 EndoVis: joints then limbs; 4 RMIT).
      dropout: dropout rate after every conv (paper: 0.1 EndoVis, 0.3 RMIT); 0 drops the layers.
        The layers share one dropout seed (``ssl_pose.model.set_dropout_seed``).
      attention: False gives the plain U-Net concatenation (Table 2's first row).
      activation: "rlrelu" (paper), "lrelu" (slope 0.2) or "relu" (Table 2).
      dilation: dilation rate of the main 3x3 convs (Table 4 tries 2).
      l2: weight of a Keras L2 kernel regulariser (``l2 * sum(w**2)``, added to
        ``model.losses``) on every conv kernel (Table 2's "+ L2"); 0 adds none.
      name: model name; default ``dau_net_<base>_<depth>``.
      rlrelu_mode: "shared" (one slope per training step, see ``ssl_pose.model.layers``) or
        "per_element" (Xu et al.).
    Returns:
      A model mapping float (batch, H, W, 3) images in [-1, 1] (H, W multiples of
      ``2**(depth-1)``, see ``check_input_size``) to float32 (batch, H, W, num_outputs) maps.
      DAU-Net-64-3 has 2,096,491 parameters with 9 outputs, 2,096,166 with 4.
    Raises:
      ValueError naming the bad argument, before any layer is created.
    """
    _validate(base_features, depth, num_outputs, dropout, activation, dilation, l2, rlrelu_mode)
    builder = _Builder(base_features, dropout, bool(attention), activation, dilation, l2,
                       rlrelu_mode)

    inputs = keras.Input(shape=(None, None, 3), name="image")
    x = InputSizeCheck(depth, name="input_check")(inputs)
    skips = []
    for level in range(depth):
        features = base_features * 2**level
        x = builder.conv_block(x, features, features, f"down_{level}")
        if level < depth - 1:
            skips.append(x)
            x = keras.layers.MaxPooling2D(2, padding="same", name=f"down_{level}.pool")(x)
    for level in reversed(range(depth - 1)):
        x = builder.up_level(x, skips[level], level)
    outputs = Conv2D(
        num_outputs, 1, kernel_initializer=_he_truncated(2 * base_features),
        bias_initializer=keras.initializers.Constant(BIAS_INIT),
        kernel_regularizer=builder.regularizer, dtype="float32", name="output")(x)
    return keras.Model(inputs, outputs, name=name or f"dau_net_{base_features}_{depth}")


def attention_model(model: keras.Model) -> keras.Model:
    """A model sharing ``model``'s weights that outputs the sigmoid map of every attention gate.

    Outputs a dict ``{"up_<l>": (batch, H / 2**l, W / 2**l, 1)}``, l = depth-2 .. 0 (``up_0`` is at
    input resolution), values in (0, 1). Raises ValueError if ``model`` has no attention gates.
    """
    gates = {layer.name.split(".")[0]: layer.output for layer in model.layers
             if layer.name.endswith(".attention.gate")}
    if not gates:
        raise ValueError(
            f"model {model.name!r} has no attention gates (built with attention=False?)")
    return keras.Model(model.input, gates, name=f"{model.name}_attention")
