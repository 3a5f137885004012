"""An independent TF1 writer of checkpoints in the original code's format, for tests.

The reference network below is written from docs/method.md section 3 with TF1 ops (conv2d,
conv2d_transpose, group norm written out, RLReLU at the inference slope, sigmoid attention) in
graph mode, with the original variable names; nothing here uses ``ssl_pose``.
"""
import math

import numpy as np
import tensorflow as tf

V1 = tf.compat.v1


def original_arrays(base, depth, outputs, seed=0):
    """Random float32 values for every variable name of the original DAU-Net-<base>-<depth>
    with ``outputs`` maps (no scope), shapes from the spec."""
    rng = np.random.default_rng(seed)
    arrays = {}

    def conv(name_w, name_b, size, c_in, c_out, transposed=False):
        shape = (size, size, c_out, c_in) if transposed else (size, size, c_in, c_out)
        arrays[name_w] = rng.normal(0, math.sqrt(2 / (size * size * c_in)), shape)
        arrays[name_b] = rng.normal(0, 0.1, (c_out,))

    norms, gates = [], []
    c_in = 3
    for level in range(depth):
        f = base * 2**level
        for i in (1, 2):
            conv(f"down_conv_{level}/w{i}", f"down_conv_{level}/b{i}", 3, c_in, f)
            norms.append(f)
            c_in = f
    for level in reversed(range(depth - 1)):
        f = base * 2 ** (level + 1)
        conv(f"up_conv_{level}/wd", f"up_conv_{level}/bd", 2, f, f // 2, transposed=True)
        gates += [(3, f, base), (3, base, round(math.sqrt(base))), (1, round(math.sqrt(base)), 1)]
        conv(f"up_conv_{level}/w1", f"up_conv_{level}/b1", 3, f, f // 2)
        conv(f"up_conv_{level}/w2", f"up_conv_{level}/b2", 3, f // 2, f // 2)
        norms += [f // 2, f // 2]
    conv("output_map/weight", "output_map/bias", 1, 2 * base // 2, outputs)
    for k, channels in enumerate(norms):
        scope = "GroupNorm" if k == 0 else f"GroupNorm_{k}"
        arrays[f"{scope}/gamma"] = rng.uniform(0.5, 1.5, (channels,))
        arrays[f"{scope}/beta"] = rng.normal(0, 0.2, (channels,))
    for k, (size, c_in, c_out) in enumerate(gates):
        scope = "Conv" if k == 0 else f"Conv_{k}"
        conv(f"{scope}/weights", f"{scope}/biases", size, c_in, c_out)
    return {name: value.astype(np.float32) for name, value in arrays.items()}


def _rlrelu(x):
    return tf.nn.relu(x) - (1 / 5.5) * tf.nn.relu(-x)


def _group_norm(x, gamma, beta):
    _, h, w, c = x.shape
    groups = min(32, c)
    grouped = tf.reshape(x, [-1, h, w, groups, c // groups])
    mean, var = tf.nn.moments(grouped, [1, 2, 4], keepdims=True)
    normalised = tf.reshape((grouped - mean) / tf.sqrt(var + 1e-6), [-1, h, w, c])
    return normalised * gamma + beta


def original_forward(v, x, depth):
    """The original network of ``depth`` levels (inference) on placeholder ``x`` with variables
    ``v[name]``."""
    norm_index, gate_index = iter(range(100)), iter(range(100))

    def conv(x, w, b):
        return tf.nn.conv2d(x, v[w], strides=1, padding="SAME") + v[b]

    def block(x, scope):
        for i in (1, 2):
            x = conv(x, f"{scope}/w{i}", f"{scope}/b{i}")
            k = next(norm_index)
            name = "GroupNorm" if k == 0 else f"GroupNorm_{k}"
            x = _rlrelu(_group_norm(x, v[f"{name}/gamma"], v[f"{name}/beta"]))
        return x

    def gate_conv(x):
        k = next(gate_index)
        name = "Conv" if k == 0 else f"Conv_{k}"
        return conv(x, f"{name}/weights", f"{name}/biases")

    skips = []
    for level in range(depth):
        x = block(x, f"down_conv_{level}")
        if level < depth - 1:
            skips.append(x)
            x = tf.nn.max_pool2d(x, 2, 2, "SAME")
    for level in reversed(range(depth - 1)):
        _, h, w, _ = x.shape
        wd = v[f"up_conv_{level}/wd"]
        up = tf.nn.conv2d_transpose(
            x, wd, output_shape=[tf.shape(x)[0], 2 * h, 2 * w, wd.shape[2]], strides=2,
            padding="VALID") + v[f"up_conv_{level}/bd"]
        x = tf.concat([skips[level], _rlrelu(up)], axis=-1)
        gate = tf.sigmoid(gate_conv(_rlrelu(gate_conv(_rlrelu(gate_conv(x))))))
        x = block(x * gate, f"up_conv_{level}")
    return conv(x, "output_map/weight", "output_map/bias")


def save_tf1(prefix, arrays, images=None, scope="dau-net/", extra=()):
    """Saves ``arrays`` as TF1 variables ``scope + name`` (plus optimizer slots and ``extra``)
    with ``tf.compat.v1.train.Saver``, as the original code wrote its checkpoints.

    With ``images``, also runs the original network on them and returns its output.
    """
    with tf.Graph().as_default():
        variables = {scope + name: V1.get_variable(scope + name, initializer=value)
                     for name, value in arrays.items()}
        some = scope + "down_conv_0/w1"
        for name in (some + "/Adam", some + "/Adam_1", "Adam/" + some, "beta1_power",
                     "beta2_power", *extra):
            shape = arrays["down_conv_0/w1"].shape if "/w1" in name else ()
            variables[name] = V1.get_variable(name, initializer=np.ones(shape, np.float32))
        output = None
        if images is not None:
            x = V1.placeholder(tf.float32, [None, *images.shape[1:]])
            by_name = {name: variables[scope + name] for name in arrays}
            depth = sum(1 for name in arrays if name.startswith("down_conv_")
                        and name.endswith("/w1"))
            output_op = original_forward(by_name, x, depth)
        with V1.Session() as session:
            session.run(V1.global_variables_initializer())
            if images is not None:
                output = session.run(output_op, {x: images})
            V1.train.Saver(variables).save(session, prefix)
    return output
