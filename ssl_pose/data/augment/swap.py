"""Swap sides and random swapping (the paper's Training Details, docs/method.md section 7).

Both cut the frame at a vertical split column found from the clasper annotations (EndoVis
joint names, ``ssl_pose.config.ENDOVIS_SPEC``; with a subset of its joints, ``joint_names``
says which are present, and the rules below use those). Columns ``[0, s)`` are the left part, ``[s, W)``
the right part; a keypoint belongs to the column of its nearest pixel, ``floor(x + 0.5)``.

Split column ``s`` (network-input pixels, rounded, clipped to [0, W]):
  * an instrument's clasper position is the mean x of its annotated claspers (LeftClasper,
    RightClasper); instruments without a clasper annotation are ignored;
  * two or more instruments: the midpoint between neighbouring clasper positions (with more
    than two, the widest gap);
  * one instrument: ``SINGLE_INSTRUMENT_OFFSET`` = 20 network px beside its clasper, on the side
    away from its shaft (the shaft side is taken from the Shaft joint, else End, else Head; with
    none of them annotated the split is at the clasper). The original measured these 20 px on
    labels resized to the network input, so the unit is network pixels at any input size;
  * no clasper annotated: the frame centre ``W // 2``.
The original took the clasper position from the first LeftClasper peak of its (resized) maps
and the shaft side from whether the shaft lay right of the frame centre; the rule above follows
the paper's wording (split at the claspers) on the annotated keypoints instead.
"""
from __future__ import annotations

import tensorflow as tf

from ssl_pose.config import ENDOVIS_SPEC
from ssl_pose.data.augment.geometric import BLACK, frame_size, replace

SINGLE_INSTRUMENT_OFFSET = 20.0
CLASPER_NAMES = ("LeftClasper", "RightClasper")
SHAFT_SIDE_NAMES = ("Shaft", "End", "Head")  # the first annotated one gives the shaft side


def _indices(joint_names, wanted) -> list[int]:
    return [joint_names.index(name) for name in wanted if name in joint_names]


def split_column(keypoints, width, joint_names=ENDOVIS_SPEC.joint_names):
    """The split column ``s`` (int32 scalar in [0, width]) of a frame's ``(I, J, 2)`` keypoints.

    ``joint_names`` names the J joints (EndoVis names; a subset of them when training on some
    joints only). Raises ValueError if J is static and differs from ``len(joint_names)``.
    """
    joint_names = tuple(joint_names)
    if keypoints.shape[-2] is not None and keypoints.shape[-2] != len(joint_names):
        raise ValueError(f"keypoints hold {keypoints.shape[-2]} joints but joint_names names "
                         f"{len(joint_names)}: {joint_names}")
    centre = tf.cast(width // 2, tf.float32)
    clasper_joints = _indices(joint_names, CLASPER_NAMES)
    side_joints = _indices(joint_names, SHAFT_SIDE_NAMES)
    if not clasper_joints:  # no clasper can be annotated: the frame centre
        return tf.cast(centre, tf.int32)
    x = keypoints[..., 0]
    claspers = tf.gather(x, clasper_joints, axis=-1)  # (I, claspers)
    known = tf.math.is_finite(claspers)
    count = tf.reduce_sum(tf.cast(known, tf.float32), axis=-1)
    present = count > 0
    clasper_x = tf.reduce_sum(tf.where(known, claspers, 0.0), axis=-1) / tf.maximum(count, 1.0)
    n_present = tf.reduce_sum(tf.cast(present, tf.int32))
    width_f = tf.cast(width, tf.float32)

    # Two or more: midpoint of the widest gap between neighbouring clasper positions.
    inf = float("inf")
    ordered = tf.sort(tf.concat([tf.where(present, clasper_x, inf), [inf, inf]], axis=0))
    gaps = ordered[1:] - ordered[:-1]
    widest = tf.argmax(tf.where(tf.math.is_finite(gaps), gaps, -1.0), output_type=tf.int32)
    between = 0.5 * (tf.gather(ordered, widest) + tf.gather(ordered, widest + 1))

    # One: 20 px beside the clasper, away from the shaft side.
    only = tf.argmax(tf.cast(present, tf.int32), output_type=tf.int32)
    single_x = tf.gather(clasper_x, only)
    side = 0.0
    if side_joints:
        side_x = tf.gather(tf.gather(x, only), side_joints)
        side_known = tf.math.is_finite(side_x)
        first_side = tf.gather(side_x,
                               tf.argmax(tf.cast(side_known, tf.int32), output_type=tf.int32))
        side = tf.where(tf.reduce_any(side_known), tf.sign(first_side - single_x), 0.0)
    beside = single_x - side * SINGLE_INSTRUMENT_OFFSET

    split = tf.where(n_present >= 2, between, tf.where(n_present == 1, beside, centre))
    return tf.cast(tf.clip_by_value(tf.round(split), 0.0, width_f), tf.int32)


def _columns(keypoints):
    return tf.floor(keypoints[..., 0] + 0.5)


def swap_sides(sample, seed=None, joint_names=ENDOVIS_SPEC.joint_names):
    """Cyclic horizontal roll so that the part right of the split column comes first.

    Image and maps are rolled by ``-s``; a keypoint in column ``c >= s`` moves by ``-s``, one
    left of ``s`` by ``W - s``. ``joint_names`` as for ``split_column``.
    """
    del seed
    _, width = frame_size(sample)
    s = split_column(sample["keypoints"], width, joint_names)
    kp = sample["keypoints"]
    s_f = tf.cast(s, tf.float32)
    wrapped = kp[..., 0] + tf.cast(width, tf.float32) - s_f
    x = tf.where(_columns(kp) >= s_f, kp[..., 0] - s_f, wrapped)
    return replace(
        sample,
        image=tf.roll(sample["image"], -s, axis=1),
        maps=tf.roll(sample["maps"], -s, axis=1),
        keypoints=tf.stack([x, kp[..., 1]], axis=-1),
    )


def _carry(keypoints, start, stop, dest):
    """Keypoints of columns ``[start, stop)`` moved so that ``start`` lands on ``dest``."""
    cols = _columns(keypoints)
    inside = (cols >= tf.cast(start, tf.float32)) & (cols < tf.cast(stop, tf.float32))
    x = keypoints[..., 0] - tf.cast(start - dest, tf.float32)
    moved = tf.stack([x, keypoints[..., 1]], axis=-1)
    return tf.where(inside[..., None], moved, float("nan"))


def _present_first(keypoints, rows):
    """Instruments with any annotated joint first (stable order), then ``rows`` of them."""
    present = tf.reduce_any(tf.math.is_finite(keypoints[..., 0]), axis=-1)
    order = tf.argsort(tf.cast(~present, tf.int32), stable=True)
    return tf.gather(keypoints, order[:rows])


def random_swap(sample, partner, seed, joint_names=ENDOVIS_SPEC.joint_names):
    """Random swapping: join one side of ``sample`` with the complementary side of ``partner``.

    Both frames are split at their own split column (``sa``, ``sb``). With probability 1/2 the
    left part of ``sample`` is joined to the right part of ``partner``, else the left part of
    ``partner`` to the right part of ``sample``. With left part ``[0, sl)`` and right part
    ``[sr, W)``: if ``sl < sr`` the ``sr - sl`` missing columns are zero-padded in the middle
    (black image, zero maps, as the original padded 8-bit images); if ``sl > sr`` the
    ``sl - sr`` extra columns are cropped at the outer edges, ``(sl - sr) // 2`` from the left
    part's left edge and the rest from the right part's right edge. The maps undergo the
    identical cut and join (the original's index bugs are not reproduced).

    Keypoints: joints of both frames that survive in a kept part move with it, the others
    become NaN; instruments with any surviving joint come first (those of the left part, then
    those of the right part, each in their original order), and the result keeps ``I`` rows
    (NaN padded; should more than ``I`` instruments survive, the last are dropped from the
    keypoints, though the maps still show them).

    Args:
      sample, partner: samples of the same image / maps / keypoints shapes (the partner is
        another labelled training frame).
      seed: shape-[2] int seed choosing which frame gives the left part.
      joint_names: the keypoints' joints, as for ``split_column``.
    """
    _, width = frame_size(sample)
    sa = split_column(sample["keypoints"], width, joint_names)
    sb = split_column(partner["keypoints"], width, joint_names)
    sample_left = tf.random.stateless_uniform([], seed, minval=0, maxval=2, dtype=tf.int32) > 0
    left_split = tf.where(sample_left, sa, sb)
    right_split = tf.where(sample_left, sb, sa)

    excess = tf.maximum(left_split - right_split, 0)
    left_crop = excess // 2
    right_crop = excess - left_crop
    left_width = left_split - left_crop
    pad = tf.maximum(right_split - left_split, 0)
    right_dest = left_width + pad

    def join(a, b, fill):
        left_src = tf.where(sample_left, a, b)
        right_src = tf.where(sample_left, b, a)
        both = tf.concat([left_src, right_src], axis=1)
        c = tf.range(width)
        in_left = c < left_width
        in_right = c >= right_dest
        index = tf.where(in_left, c + left_crop, width + right_split + c - right_dest)
        index = tf.clip_by_value(index, 0, 2 * width - 1)
        keep = (in_left | in_right)[None, :, None]
        return tf.where(keep, tf.gather(both, index, axis=1), fill)

    kp_a, kp_b = sample["keypoints"], partner["keypoints"]
    right_stop = width - right_crop
    a_as_left = _carry(kp_a, left_crop, left_split, 0)
    a_as_right = _carry(kp_a, right_split, right_stop, right_dest)
    b_as_left = _carry(kp_b, left_crop, left_split, 0)
    b_as_right = _carry(kp_b, right_split, right_stop, right_dest)
    left_kp = tf.where(sample_left, a_as_left, b_as_left)
    right_kp = tf.where(sample_left, b_as_right, a_as_right)
    rows = kp_a.shape[0] if kp_a.shape[0] is not None else tf.shape(kp_a)[0]
    keypoints = _present_first(tf.concat([left_kp, right_kp], axis=0), rows)
    return replace(
        sample,
        image=join(sample["image"], partner["image"], BLACK),
        maps=join(sample["maps"], partner["maps"], 0.0),
        keypoints=keypoints,
    )
