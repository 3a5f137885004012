"""Augmentation of (image, target maps, keypoints) samples in pure TensorFlow.

Ops (``op(sample, seed) -> sample``, stateless and deterministic given the seed):
``geometric`` (flips, translation, rotation, elastic displacement), ``swap`` (swap sides,
random swapping with a partner sample), ``photometric`` (image-only colour, noise, blur and
erasing ops). ``policies`` composes them into the paper's named policies.
"""
from ssl_pose.data.augment.geometric import (
    elastic,
    hflip,
    rotate10,
    rotate20,
    rotate_by,
    shift,
    translate,
    vflip,
    warp_by_displacement,
)
from ssl_pose.data.augment.photometric import (
    blur,
    brightness,
    contrast,
    gaussian_noise,
    histogram_equalization,
    pepper,
    random_erasing,
    salt,
    saturation,
    speckle,
)
from ssl_pose.data.augment.policies import (
    KEYPOINT_OPS,
    OPS,
    POLICIES,
    POLICY_NAMES,
    Policy,
    apply_policy,
    get_policy,
    lazy_partner,
    policy_needs_partner,
    policy_stages,
    policy_without_keypoint_ops,
    stage_choices,
    uses_partner,
)
from ssl_pose.data.augment.swap import random_swap, split_column, swap_sides
