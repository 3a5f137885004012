"""Augmentation policies: the original's staged composition with the paper's op lists.

A policy is a sequence of stages; each stage applies exactly one of its ops, chosen uniformly
(docs/method.md section 7): stage 1 one of {none, hflip, vflip}; stage 2 one of the policy's
geometric ops; stage 3 (RMIT "heavy") one of the photometric ops.

Stage 1 of every policy but "none" is {none, hflip, vflip}; the policies differ in the rest:
  * "endovis": stage 2 {translate, rotate20, none, swap_sides, random_swap};
  * "endovis_no_random_swap": stage 2 {translate, rotate20, none, swap_sides};
  * "endovis_elastic": stage 2 {translate, rotate20, none, swap_sides, elastic};
  * "endovis_heavy": stage 2 as "endovis_no_random_swap"; stage 3 as "rmit_heavy";
  * "rmit_heavy": stage 2 {translate, rotate10, none}; stage 3 {brightness, contrast,
    saturation, histogram_equalization, blur, gaussian_noise, pepper, salt, speckle,
    random_erasing, none};
  * "geometric": stage 2 {translate, rotate10, none};
  * "none": no stage at all.

The EndoVis policies share one geometric stage (the paper's EndoVis list: flip, translation,
rotation by 20 degrees; swap sides as the original composed it), so that each step of Table 4
changes only what the paper says it changed: "endovis_heavy" (its "30% dropout"
and "Dilated Conv" rows: the RMIT setup's colour and noise stage on EndoVis's geometric ops)
-> "endovis_no_random_swap" ("10% dropout": colour augmentation removed) -> "endovis"
("Random Swap") -> "endovis_elastic" ("Elastic Disp.": elastic displacement in place of
random swapping). "geometric" is Table 2's "augmentation" rows (RMIT without stage 3). The
original's RMIT stage 3 lacked the noise and erasing ops; the paper's full list is used.
Functions taking a policy accept its name or a ``Policy`` value (e.g. from
``policy_without_keypoint_ops``, for frames without keypoints).

Randomness: ``seed`` (int32/int64, shape [2]) is split into one choice seed and one op seed per
stage, so ``stage_choices(policy, seed)`` gives the same choices ``apply_policy`` makes. A
pipeline that loads random-swap partners lazily does::

    partner = lazy_partner(policy, seed, load_partner, sample)  # tf.cond on uses_partner
    sample = apply_policy(sample, policy, seed, partner)
"""
from __future__ import annotations

import dataclasses

import tensorflow as tf

from ssl_pose.config import ENDOVIS_SPEC
from ssl_pose.data.augment import geometric, photometric, swap

RANDOM_SWAP = "random_swap"

OPS = {
    "none": geometric.identity,
    "hflip": geometric.hflip,
    "vflip": geometric.vflip,
    "translate": geometric.translate,
    "rotate20": geometric.rotate20,
    "rotate10": geometric.rotate10,
    "elastic": geometric.elastic,
    "swap_sides": swap.swap_sides,
    "brightness": photometric.brightness,
    "contrast": photometric.contrast,
    "saturation": photometric.saturation,
    "histogram_equalization": photometric.histogram_equalization,
    "blur": photometric.blur,
    "gaussian_noise": photometric.gaussian_noise,
    "pepper": photometric.pepper,
    "salt": photometric.salt,
    "speckle": photometric.speckle,
    "random_erasing": photometric.random_erasing,
}  # plus RANDOM_SWAP, which also takes the partner sample

_FLIPS = ("none", "hflip", "vflip")
_PHOTOMETRIC = (
    "brightness", "contrast", "saturation", "histogram_equalization", "blur", "gaussian_noise",
    "pepper", "salt", "speckle", "random_erasing", "none",
)


@dataclasses.dataclass(frozen=True)
class Policy:
    """A named sequence of stages; each stage is a tuple of op names (keys of ``OPS`` or
    ``RANDOM_SWAP``), one of which is applied, chosen uniformly."""

    name: str
    stages: tuple[tuple[str, ...], ...]

    def __post_init__(self):
        for stage in self.stages:
            if not stage:
                raise ValueError(f"policy {self.name!r} has an empty stage")
            unknown = [op for op in stage if op not in OPS and op != RANDOM_SWAP]
            if unknown:
                raise ValueError(
                    f"policy {self.name!r} names unknown ops {unknown}; expected names of "
                    f"{sorted(OPS) + [RANDOM_SWAP]}"
                )


_ENDOVIS_GEOMETRIC = ("translate", "rotate20", "none", "swap_sides")

POLICIES = {
    p.name: p
    for p in (
        Policy("endovis", (_FLIPS, _ENDOVIS_GEOMETRIC + (RANDOM_SWAP,))),
        Policy("endovis_no_random_swap", (_FLIPS, _ENDOVIS_GEOMETRIC)),
        Policy("endovis_elastic", (_FLIPS, _ENDOVIS_GEOMETRIC + ("elastic",))),
        Policy("endovis_heavy", (_FLIPS, _ENDOVIS_GEOMETRIC, _PHOTOMETRIC)),
        Policy("rmit_heavy", (_FLIPS, ("translate", "rotate10", "none"), _PHOTOMETRIC)),
        Policy("geometric", (_FLIPS, ("translate", "rotate10", "none"))),
        Policy("none", ()),
    )
}
POLICY_NAMES = tuple(POLICIES)
# Ops that place their cut from the keypoints: meaningless on frames without annotations.
KEYPOINT_OPS = ("swap_sides", RANDOM_SWAP)


def get_policy(policy) -> Policy:
    """``policy`` itself if a ``Policy``, else the named one; raises ValueError listing names."""
    if isinstance(policy, Policy):
        return policy
    try:
        return POLICIES[policy]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown augmentation policy {policy!r}; expected one of {POLICY_NAMES} "
            "(see ssl_pose/data/augment/policies.py)"
        ) from None


def policy_stages(policy) -> tuple[tuple[str, ...], ...]:
    """The op names of each stage of ``policy`` (a name or a ``Policy``)."""
    return get_policy(policy).stages


def policy_needs_partner(policy) -> bool:
    """Whether ``policy`` can draw random swapping (and so needs a partner sample)."""
    return any(RANDOM_SWAP in stage for stage in policy_stages(policy))


def policy_without_keypoint_ops(policy) -> Policy:
    """``policy`` with ``KEYPOINT_OPS`` (swap sides, random swap) removed from every stage.

    For frames without annotations (unlabelled or pseudo-labelled), whose split column cannot
    be found: each stage then chooses uniformly among its remaining ops.
    """
    base = get_policy(policy)
    stages = tuple(tuple(op for op in stage if op not in KEYPOINT_OPS) for stage in base.stages)
    if stages == base.stages:
        return base
    return Policy(f"{base.name}_without_keypoint_ops", stages)


def _seeds(seed, n_stages):
    """(choice seeds, op seeds), each ``(n_stages, 2)``, derived from one shape-[2] seed."""
    seed = tf.convert_to_tensor(seed)
    if not seed.dtype.is_integer:
        raise ValueError(f"seed must be an int32/int64 tensor of shape [2]; got {seed.dtype}")
    if seed.dtype not in (tf.int32, tf.int64):
        seed = tf.cast(seed, tf.int64)
    seed = tf.ensure_shape(seed, [2])
    keys = tf.random.experimental.stateless_split(seed, 2 * n_stages)
    return keys[:n_stages], keys[n_stages:]


def stage_choices(policy, seed) -> dict:
    """The op index each stage draws for ``seed``: ``{"stage1": int32 scalar, ...}``.

    Index ``k`` of stage ``n`` names ``policy_stages(policy)[n - 1][k]``.
    """
    stages = policy_stages(policy)
    if not stages:
        return {}
    choice_seeds, _ = _seeds(seed, len(stages))
    return {
        f"stage{n + 1}": tf.random.stateless_uniform(
            [], choice_seeds[n], minval=0, maxval=len(ops), dtype=tf.int32
        )
        for n, ops in enumerate(stages)
    }


def uses_partner(policy, seed) -> tf.Tensor:
    """bool scalar: whether ``apply_policy(..., policy, seed, ...)`` draws random swapping."""
    if not policy_needs_partner(policy):
        return tf.constant(False)
    choices = stage_choices(policy, seed)
    drawn = [
        tf.equal(choices[f"stage{n + 1}"], ops.index(RANDOM_SWAP))
        for n, ops in enumerate(policy_stages(policy))
        if RANDOM_SWAP in ops
    ]
    return tf.reduce_any(tf.stack(drawn))


def lazy_partner(policy, seed, load_partner, sample):
    """The random-swap partner, loaded only when ``seed`` draws random swapping.

    ``load_partner() -> sample`` runs inside a ``tf.cond``; otherwise ``sample`` stands in
    (unused by the op then drawn). Pass the result as ``apply_policy``'s ``partner``.
    """
    return tf.cond(uses_partner(policy, seed), load_partner, lambda: sample)


def apply_policy(sample, policy, seed, partner=None, joint_names=ENDOVIS_SPEC.joint_names):
    """Augment one sample with ``policy``: each stage applies one uniformly chosen op.

    Args:
      sample: ``{"image": (H, W, 3) in [-1, 1], "maps": (H, W, C), "keypoints": (I, J, 2)}``
        float32, keypoints in network-input px, NaN padded (other keys pass through).
      policy: a name of ``POLICY_NAMES`` or a ``Policy``.
      seed: int32/int64 shape-[2] seed; the same seed gives the same output.
      partner: a second labelled sample of the same shapes, required when
        ``policy_needs_partner(policy)`` (used only when random swapping is drawn).
      joint_names: the names of the keypoints' J joints, which swap sides and random swapping
        place their cut from (``ssl_pose.data.augment.swap``); the full EndoVis layout unless
        training on some joints only.

    Returns:
      The augmented sample, same structure and static shapes. Works eagerly, under
      ``tf.function`` and in ``tf.data`` maps (stages dispatch with ``tf.switch_case``).
    """
    stages = policy_stages(policy)
    if policy_needs_partner(policy) and partner is None:
        raise ValueError(
            f"augmentation policy {get_policy(policy).name!r} includes {RANDOM_SWAP!r} and needs "
            "a partner sample (another labelled training frame); see "
            "ssl_pose/data/augment/policies.py"
        )
    for key in ("image", "maps", "keypoints"):
        if key not in sample:
            raise ValueError(f"sample lacks {key!r}; expected keys image, maps, keypoints")
    if not stages:
        return sample
    choices = stage_choices(policy, seed)
    _, op_seeds = _seeds(seed, len(stages))
    for n, ops in enumerate(stages):
        op_seed = op_seeds[n]

        def branch(name, current=sample, op_seed=op_seed):
            if name == RANDOM_SWAP:
                return lambda: swap.random_swap(current, partner, op_seed, joint_names)
            if name in KEYPOINT_OPS:
                return lambda: OPS[name](current, op_seed, joint_names)
            return lambda: OPS[name](current, op_seed)

        out = tf.switch_case(choices[f"stage{n + 1}"], [branch(name) for name in ops])
        sample = {k: tf.ensure_shape(v, sample[k].shape) for k, v in out.items()}
    return sample
