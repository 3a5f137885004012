"""What the machine computes fast: the ``precision="auto"`` choice of a Keras dtype policy,
TensorFlow's oneDNN CPU kernels (``use_onednn_kernels``, run by ``import ssl_pose``) and, for
the commands that only run fixed weights, oneDNN's constant-filter convolutions
(``assume_frozen_weights``), which training processes refuse
(``check_weights_can_train``).

``auto`` resolves to ``mixed_float16`` (with loss scaling in the training loop) when TensorFlow
sees a GPU, to ``mixed_bfloat16`` when the CPU computes bfloat16 natively (AMX-BF16 or
AVX512-BF16 in ``/proc/cpuinfo``), and to ``float32`` otherwise: on a CPU without native
bfloat16, TensorFlow emulates it and a mixed_bfloat16 training step is several times slower
than a float32 one (README.md, "Speed").
"""
from __future__ import annotations

import os
import sys
import warnings

ONEDNN_ENV = "TF_ENABLE_ONEDNN_OPTS"
FROZEN_WEIGHTS_ENV = "TF_ONEDNN_ASSUME_FROZEN_WEIGHTS"
_TENSORFLOW_BOOLS = {"1": True, "true": True, "0": False, "false": False}
AUTO = "auto"
CONCRETE_PRECISIONS = ("float32", "mixed_bfloat16", "mixed_float16")
BFLOAT16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")
CPUINFO = "/proc/cpuinfo"


def cpu_flags(path: str = CPUINFO) -> set[str]:
    """The feature flags of the first CPU listed in ``path`` (empty where it is unreadable,
    e.g. off Linux)."""
    try:
        with open(path) as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def has_native_bfloat16(flags: set[str] | None = None) -> bool:
    """Whether the CPU (``flags``, default ``cpu_flags()``) computes bfloat16 natively."""
    flags = cpu_flags() if flags is None else flags
    return any(f in flags for f in BFLOAT16_CPU_FLAGS)


def has_gpu() -> bool:
    """Whether TensorFlow sees at least one GPU."""
    import tensorflow as tf

    return bool(tf.config.list_physical_devices("GPU"))


def resolve_precision(precision: str, gpu: bool | None = None,
                      native_bfloat16: bool | None = None) -> str:
    """``precision`` itself when concrete; for ``"auto"`` the policy this machine runs fastest
    (module docstring). ``gpu`` / ``native_bfloat16`` override the detection (tests)."""
    if precision != AUTO:
        return precision
    if has_gpu() if gpu is None else gpu:
        return "mixed_float16"
    if has_native_bfloat16() if native_bfloat16 is None else native_bfloat16:
        return "mixed_bfloat16"
    return "float32"


def onednn_kernels_on() -> bool:
    """Whether the loaded TensorFlow runs its oneDNN CPU kernels (imports TensorFlow)."""
    from tensorflow.python.util import _pywrap_util_port

    return bool(_pywrap_util_port.IsMklEnabled())


def use_onednn_kernels(environ=os.environ) -> None:
    """Asks TensorFlow for its oneDNN CPU kernels (``TF_ENABLE_ONEDNN_OPTS=1``) unless ``environ``
    already says yes or no.

    TensorFlow turns them on by itself only on CPUs it deems recent (with AVX512-VNNI or newer);
    on older x86 CPUs its default Eigen kernels make a DAU-Net training step much slower (the
    gradients of the convolutions above all; README.md, "Speed"). TensorFlow reads the variable
    once, when it loads, so ``import ssl_pose`` runs this before TensorFlow is imported; when
    TensorFlow was imported first, it warns that the setting comes too late.
    """
    if ONEDNN_ENV in environ:
        return
    environ[ONEDNN_ENV] = "1"
    if "tensorflow" in sys.modules:
        warnings.warn(
            f"tensorflow was imported before ssl_pose, so {ONEDNN_ENV}=1 comes too late for "
            "its oneDNN CPU kernels; import ssl_pose first, or set the variable in the shell "
            "(README.md, 'Speed')", stacklevel=3)


def frozen_weights_assumed(environ=os.environ) -> bool | None:
    """What ``environ``'s ``TF_ONEDNN_ASSUME_FROZEN_WEIGHTS`` tells TensorFlow's oneDNN
    convolutions: True (every filter is constant), False, or None when it is unset.

    TensorFlow reads the value as a bool, 0 / 1 / false / true in any letter case, and aborts
    its process at the first convolution on any other value (an empty one included); so any
    other value raises ValueError here, naming the variable and its value.
    """
    if FROZEN_WEIGHTS_ENV not in environ:
        return None
    value = environ[FROZEN_WEIGHTS_ENV]
    if value.lower() not in _TENSORFLOW_BOOLS:
        raise ValueError(
            f"{FROZEN_WEIGHTS_ENV}={value!r} in the environment is not a value TensorFlow "
            f"reads (it would abort at its first convolution): expected 1 or true, 0 or "
            f"false, or the variable unset (README.md, 'Speed')")
    return _TENSORFLOW_BOOLS[value.lower()]


def assume_frozen_weights(environ=os.environ) -> None:
    """Tells TensorFlow's oneDNN convolutions that every filter is constant
    (``TF_ONEDNN_ASSUME_FROZEN_WEIGHTS=1``) unless ``environ`` already says yes or no
    (ValueError for a value TensorFlow cannot read, ``frozen_weights_assumed``).

    For the processes that run one network's restored weights and nothing else
    (``experiments.predict``, ``experiments.evaluate`` and ``experiments.pseudo_label``, as
    their ``cli.run`` setup, so not when a test calls their ``main`` in its own process). Without
    it TensorFlow hands a batch-1 float32 convolution its filter in the plain HWIO layout, for
    which oneDNN has only its im2col-and-GEMM kernel on an AVX2 CPU: DAU-Net-64-3 at batch 1
    took longer than at batch 2 (README.md, "Speed"). With it, each convolution reorders its
    filter once, on its first call, and keeps that copy. So it is wrong in a process whose
    weights change after their first convolution (training, ``check_weights_can_train``),
    whose filters are computed (the augmentations' blurs) or that calls convolutions eagerly
    with other weights. TensorFlow reads the variable once, at its first convolution.
    """
    frozen_weights_assumed(environ)
    environ.setdefault(FROZEN_WEIGHTS_ENV, "1")


def check_weights_can_train(environ=os.environ) -> None:
    """Raises ValueError unless ``environ`` lets TensorFlow's convolutions see their filters
    change: with ``TF_ONEDNN_ASSUME_FROZEN_WEIGHTS`` true (a user's shell), each convolution
    keeps running with the filter of its first call, and a training run's weights would
    change while its convolutions do not. Also raises for a value TensorFlow cannot read
    (``frozen_weights_assumed``). For every process that trains, before its first step."""
    if frozen_weights_assumed(environ):
        raise ValueError(
            f"{FROZEN_WEIGHTS_ENV}={environ[FROZEN_WEIGHTS_ENV]!r} in the environment tells "
            f"TensorFlow that convolution filters never change, so training would keep "
            f"running each convolution with its first weights; unset it (or set it to 0) to "
            f"train: the inference commands set it themselves (README.md, 'Speed')")


def check_dilation_can_train(dilation: int, gpu: bool | None = None,
                             onednn: bool | None = None) -> None:
    """Raises ValueError when a network of dilation rate ``dilation`` cannot train here: on a
    CPU, TensorFlow's input gradient of a dilated convolution (``Conv2DBackpropInput``) exists
    among its oneDNN kernels only (its Eigen kernel refuses dilation rates above 1), so
    without them the first training step would fail. ``gpu`` / ``onednn`` override the
    detection (tests); otherwise TensorFlow is imported."""
    if dilation <= 1 or (has_gpu() if gpu is None else gpu):
        return
    if onednn_kernels_on() if onednn is None else onednn:
        return
    raise ValueError(
        f"dilation={dilation}: on a CPU, TensorFlow computes a dilated convolution's gradient "
        f"with its oneDNN kernels only, and they are off in this process ({ONEDNN_ENV}="
        f"{os.environ.get(ONEDNN_ENV)!r}, or TensorFlow was imported before ssl_pose); unset "
        f"{ONEDNN_ENV} (README.md, 'Speed') or train with dilation 1")
