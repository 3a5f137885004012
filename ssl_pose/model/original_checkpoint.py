"""Import of TF1 checkpoints written by the original implementation (docs/method.md section 3).

The original graph names its variables (scope ``dau-net/``, also accepted without it):

- main convs ``down_conv_{l}/w1|b1|w2|b2`` and ``up_conv_{l}/wd|bd|w1|b1|w2|b2`` (``wd``, the
  transposed conv, is ``[2, 2, out, in]``, the layout of a Keras Conv2DTranspose kernel), output
  ``output_map/weight|bias``;
- group norms ``GroupNorm``, ``GroupNorm_1``, ... ``/gamma|beta`` in creation order: the down
  levels 0 .. depth-1 (conv1, conv2 each), then the up levels depth-2 .. 0 (conv1, conv2);
- attention convs ``Conv``, ``Conv_1``, ... ``/weights|biases``: up level depth-2 (its 3 convs),
  then the next up level, ...

Optimizer state (``.../Adam``, ``.../Adam_1``, an ``Adam/`` prefix, ``beta1_power``,
``beta2_power``) is ignored; a mean-teacher run's ``.../ExponentialMovingAverage`` copies are
loaded instead of the raw weights with ``use_ema=True``; anything else (e.g. the ``dau-net_1/``
copy of a mean-teacher graph, ``global_step``) is ignored and listed in the report.
"""
from __future__ import annotations

import dataclasses
import os
import re

import keras
import tensorflow as tf

SCOPE = "dau-net/"
EMA_SUFFIX = "/ExponentialMovingAverage"
_OPTIMIZER_LEAVES = ("Adam", "Adam_1", "beta1_power", "beta2_power")
_DOC = "see README.md"


class CheckpointMismatchError(ValueError):
    """The checkpoint cannot fill the model: lists every missing tensor and shape mismatch."""


@dataclasses.dataclass(frozen=True)
class LoadReport:
    """What ``load_original_checkpoint`` did.

    Attributes:
      path: the checkpoint prefix read.
      loaded: model variable path -> checkpoint tensor name, for every model weight.
      ignored: reason -> checkpoint tensor names not loaded; reasons "optimizer",
        "moving average" (EMA copies when use_ema is False), "raw weights" (the non-EMA
        tensors when use_ema is True) and "other".
      scoped: whether the names carried the ``dau-net/`` scope.
      use_ema: whether the EMA copies were loaded.
    """

    path: str
    loaded: dict
    ignored: dict
    scoped: bool
    use_ema: bool

    def summary(self) -> str:
        """One human-readable paragraph: counts of loaded and ignored tensors by reason."""
        parts = [f"{len(names)} {reason}" for reason, names in self.ignored.items() if names]
        source = "EMA copies" if self.use_ema else "weights"
        return (f"loaded {len(self.loaded)} {source} from {self.path} "
                f"({'with' if self.scoped else 'without'} the {SCOPE!r} scope); ignored "
                + (", ".join(parts) if parts else "nothing"))


def original_weight_names(model: keras.Model) -> dict:
    """Maps each weight of a ``build_dau_net`` model (by variable path) to its original name.

    Names are without the ``dau-net/`` scope. Weights the original has no name for are absent.
    """
    layers = {layer.name: layer for layer in model.layers}
    depth = sum(1 for name in layers if re.fullmatch(r"down_\d+\.conv1", name))
    up_levels = list(reversed(range(depth - 1)))
    names = {}

    def add(layer_name, attr, original):
        layer = layers.get(layer_name)
        if layer is not None:
            names[getattr(layer, attr).path] = original

    for level in range(depth):
        for i in (1, 2):
            add(f"down_{level}.conv{i}", "kernel", f"down_conv_{level}/w{i}")
            add(f"down_{level}.conv{i}", "bias", f"down_conv_{level}/b{i}")
    for level in up_levels:
        add(f"up_{level}.upconv", "kernel", f"up_conv_{level}/wd")
        add(f"up_{level}.upconv", "bias", f"up_conv_{level}/bd")
        for i in (1, 2):
            add(f"up_{level}.conv{i}", "kernel", f"up_conv_{level}/w{i}")
            add(f"up_{level}.conv{i}", "bias", f"up_conv_{level}/b{i}")
    add("output", "kernel", "output_map/weight")
    add("output", "bias", "output_map/bias")

    norms = [f"down_{level}.norm{i}" for level in range(depth) for i in (1, 2)]
    norms += [f"up_{level}.norm{i}" for level in up_levels for i in (1, 2)]
    for k, layer_name in enumerate(norms):
        scope = "GroupNorm" if k == 0 else f"GroupNorm_{k}"
        add(layer_name, "gamma", f"{scope}/gamma")
        add(layer_name, "beta", f"{scope}/beta")

    gates = [f"up_{level}.attention.conv{i}" for level in up_levels for i in (1, 2, 3)]
    for k, layer_name in enumerate(gates):
        scope = "Conv" if k == 0 else f"Conv_{k}"
        add(layer_name, "kernel", f"{scope}/weights")
        add(layer_name, "bias", f"{scope}/biases")
    return names


def original_prefix(path: str) -> str:
    """The TF1 checkpoint prefix ``path`` names: ``path`` itself, or a directory's latest.

    Raises ValueError naming ``path`` if it does not exist or a directory holds no checkpoint.
    """
    if os.path.isdir(path):
        prefix = tf.train.latest_checkpoint(path)
        if prefix is None:
            raise ValueError(f"no checkpoint in directory {path!r}: expected a 'checkpoint' "
                             f"state file written by tf.train.Saver ({_DOC})")
        return prefix
    if not (os.path.exists(path) or os.path.exists(path + ".index")):
        raise ValueError(f"checkpoint {path!r} does not exist: expected a TF checkpoint prefix "
                         f"(with {path}.index) or a directory holding one ({_DOC})")
    return path


def open_original_checkpoint(path: str) -> tf.train.CheckpointReader:
    """A reader of the TF1 checkpoint at ``path`` (a prefix, or a directory: its latest).

    Raises ValueError naming ``path`` if it does not exist or is not a TF checkpoint.
    """
    prefix = original_prefix(path)
    try:
        return tf.train.load_checkpoint(prefix)
    except (tf.errors.OpError, ValueError) as e:
        raise ValueError(f"{prefix!r} is not a readable TF checkpoint ({type(e).__name__}: "
                         f"{str(e).splitlines()[0]}); {_DOC}") from None


def _is_optimizer(name: str) -> bool:
    return name.startswith("Adam/") or name.rsplit("/", 1)[-1] in _OPTIMIZER_LEAVES


def infer_original_config(path: str) -> dict:
    """``base_features``, ``depth`` and ``num_outputs`` of the network in an original checkpoint.

    Read from the shapes of ``down_conv_0/w1`` (out channels), the count of ``down_conv_{l}``
    scopes and ``output_map/weight``. Raises ValueError naming ``path`` if they are absent.
    """
    shapes = open_original_checkpoint(path).get_variable_to_shape_map()
    scope = SCOPE if any(k.startswith(SCOPE) for k in shapes) else ""
    first, output = scope + "down_conv_0/w1", scope + "output_map/weight"
    if first not in shapes or output not in shapes:
        raise ValueError(f"{path!r} holds no {first!r} / {output!r}: not a checkpoint of the "
                         f"original DAU-Net ({_DOC})")
    depth = 0
    while f"{scope}down_conv_{depth}/w1" in shapes:
        depth += 1
    return {"base_features": int(shapes[first][-1]), "depth": depth,
            "num_outputs": int(shapes[output][-1])}


def load_original_checkpoint(model: keras.Model, path: str, use_ema: bool = False) -> LoadReport:
    """Loads an original TF1 checkpoint into a ``build_dau_net`` model (module docstring).

    Args:
      model: a model from ``build_dau_net`` with the checkpoint's base features, depth and
        outputs (``infer_original_config`` reads them from the checkpoint).
      path: checkpoint prefix (``.../model.ckpt-1000``) or a directory (its latest checkpoint).
      use_ema: load the ``.../ExponentialMovingAverage`` copies (a mean-teacher run's teacher).
    Returns:
      A LoadReport of the loaded and ignored tensors.
    Raises:
      ValueError naming ``path`` if it is not a checkpoint; CheckpointMismatchError (before
      assigning anything) listing every model weight without a tensor and every tensor whose
      shape differs from its weight's.
    """
    reader = open_original_checkpoint(path)
    shapes = reader.get_variable_to_shape_map()
    scoped = any(k.startswith(SCOPE) for k in shapes)
    scope = SCOPE if scoped else ""
    suffix = EMA_SUFFIX if use_ema else ""
    names = original_weight_names(model)

    missing, mismatched, assignments = [], [], []
    for weight in model.weights:
        original = names.get(weight.path)
        if original is None:
            missing.append(f"{weight.path} (no original name)")
            continue
        key = scope + original + suffix
        if key not in shapes:
            missing.append(f"{weight.path} <- {key}")
        elif tuple(shapes[key]) != tuple(weight.shape):
            mismatched.append(f"{key}: checkpoint {tuple(shapes[key])}, "
                              f"model {weight.path} {tuple(weight.shape)}")
        else:
            assignments.append((weight, key))
    if missing or mismatched:
        lines = [f"cannot load {path!r} into model {model.name!r}"]
        if "_CHECKPOINTABLE_OBJECT_GRAPH" in shapes:
            lines.append("(it is a TF2 object-based checkpoint: "
                         "use ssl_pose.run_dir.restore_weights)")
        lines += [f"{len(missing)} model weights not found in the checkpoint:"]
        lines += [f"  {m}" for m in missing]
        lines += [f"{len(mismatched)} tensors with a different shape:"]
        lines += [f"  {m}" for m in mismatched]
        lines.append(f"Check --base_features/--depth/--num_outputs and {_DOC}.")
        raise CheckpointMismatchError("\n".join(lines))

    for weight, key in assignments:
        weight.assign(reader.get_tensor(key))
    used = {key for _, key in assignments}
    ignored = {"optimizer": [], "moving average": [], "raw weights": [], "other": []}
    for key in sorted(shapes):
        if key in used:
            continue
        if _is_optimizer(key):
            ignored["optimizer"].append(key)
        elif key.endswith(EMA_SUFFIX) and not use_ema:
            ignored["moving average"].append(key)
        elif use_ema and key + EMA_SUFFIX in used:
            ignored["raw weights"].append(key)
        else:
            ignored["other"].append(key)
    return LoadReport(
        path=path,
        loaded={weight.path: key for weight, key in assignments},
        ignored={reason: tuple(keys) for reason, keys in ignored.items()},
        scoped=scoped,
        use_ema=use_ema,
    )
