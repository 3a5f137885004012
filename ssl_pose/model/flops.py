"""Floating-point operations of a model's forward pass, counted from its layers' shapes.

Counts the multiply-adds of every ``Conv2D`` and ``Conv2DTranspose`` (2 FLOP each, bias adds
included as one FLOP per output), the layers that hold nearly all of DAU-Net's arithmetic.
Group normalisation, activations, pooling, dropout and the attention gates' elementwise
products are not counted: they are memory-bound, and their time is what a benchmark's
achieved FLOP rate shows as the gap to the convolutions' rate.
"""
from __future__ import annotations

import math

import keras
import numpy as np


def _conv_flops(layer, input_shape, output_shape) -> int:
    """FLOP of one convolution layer call for one sample (shapes without the batch axis)."""
    kh, kw = layer.kernel_size
    c_in, c_out = input_shape[-1], output_shape[-1]
    groups = getattr(layer, "groups", 1)
    bias = math.prod(output_shape) if layer.use_bias else 0
    if isinstance(layer, keras.layers.Conv2DTranspose):
        # Every input pixel scatters a kh x kw x c_out patch.
        return 2 * math.prod(input_shape[:-1]) * c_in * kh * kw * c_out + bias
    return 2 * math.prod(output_shape[:-1]) * c_out * kh * kw * (c_in // groups) + bias


def forward_flops(model: keras.Model, height: int, width: int) -> int:
    """FLOP of one forward pass of the functional ``model`` on one height x width frame.

    ``model``: a functional model whose convolutions are its own layers (as DAU-Net's are); it
    may accept any input size. The convolutions' shapes are read from one forward pass of a
    zero frame (batch 1, ``model.inputs``' channels) through a model that exposes every
    convolution's input and output.
    """
    convs = [layer for layer in model.layers
             if isinstance(layer, (keras.layers.Conv2D, keras.layers.Conv2DTranspose))]
    probe = keras.Model(model.inputs, [t for layer in convs for t in (layer.input, layer.output)])
    channels = model.inputs[0].shape[-1]
    tensors = probe([np.zeros((1, height, width, channels), np.float32)], training=False)
    return sum(_conv_flops(layer, tuple(tensors[2 * i].shape[1:]),
                           tuple(tensors[2 * i + 1].shape[1:]))
               for i, layer in enumerate(convs))
