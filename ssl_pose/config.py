"""Dataset specifications: joint names, channel order, frame and input sizes, thresholds.

This is the one table that names channels; nothing else in the package hard-codes a joint index.
Values follow docs/method.md sections 1-3 and 8 (and the paper where they differ from the
original code).

Channel order of every target / output tensor: the joints first (``joint_names``), then one
connection map per limb (``limbs``, pairs of joint indices). EndoVis therefore has 9 channels,
RMIT (single instrument, joint maps only) 4.
"""
from __future__ import annotations

import dataclasses

ENDOVIS = "endovis"
RMIT = "rmit"
DATASETS = (ENDOVIS, RMIT)


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
    """Static facts of one dataset.

    Attributes:
      name: "endovis" or "rmit".
      joint_names: joint names in channel order.
      limbs: (joint_a, joint_b) index pairs; limb i is output channel ``num_joints + i``.
      frame_size: (height, width) of the original frames, pixels.
      input_size: (height, width) of the network input in the paper.
      sigma: Gaussian width of the target maps in original-frame pixels (``exp(-d^2/sigma^2)``).
      threshold_px: detection threshold T of the metrics, original-frame pixels.
      max_instruments: most instruments the post-processing parses in one frame.
      dropout: the paper's dropout rate for this dataset (the original code had them swapped).
      augment_policy: name of the paper's augmentation policy (see ``ssl_pose.data.augment``).
      train_sequences / test_sequences: sequence numbers of each split.
      seen_test_sequences: test sequences whose instruments appear in training.
    """

    name: str
    joint_names: tuple[str, ...]
    limbs: tuple[tuple[int, int], ...]
    frame_size: tuple[int, int]
    input_size: tuple[int, int]
    sigma: float
    threshold_px: float
    max_instruments: int
    dropout: float
    augment_policy: str
    train_sequences: tuple[int, ...]
    test_sequences: tuple[int, ...]
    seen_test_sequences: tuple[int, ...]

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def num_limbs(self) -> int:
        return len(self.limbs)

    @property
    def num_maps(self) -> int:
        """Number of output channels: joint maps followed by connection maps."""
        return self.num_joints + self.num_limbs

    @property
    def unseen_test_sequences(self) -> tuple[int, ...]:
        return tuple(s for s in self.test_sequences if s not in self.seen_test_sequences)

    def joint_index(self, name: str) -> int:
        """Channel index of a joint by name; raises ValueError naming the known joints."""
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise ValueError(
                f"unknown joint {name!r} for {self.name}; expected one of {self.joint_names}"
            ) from None


ENDOVIS_SPEC = DatasetSpec(
    name=ENDOVIS,
    joint_names=("LeftClasper", "RightClasper", "Head", "Shaft", "End"),
    limbs=((0, 2), (1, 2), (2, 3), (3, 4)),
    frame_size=(576, 720),
    input_size=(256, 320),
    sigma=20.0,
    threshold_px=20.0,
    max_instruments=2,
    dropout=0.1,
    augment_policy="endovis",
    train_sequences=(1, 2, 3, 4),
    test_sequences=(1, 2, 3, 4, 5, 6),
    seen_test_sequences=(1, 2, 3, 4),
)

RMIT_SPEC = DatasetSpec(
    name=RMIT,
    joint_names=("Tip1", "Tip2", "Shaft", "End"),
    limbs=(),
    frame_size=(480, 640),
    input_size=(288, 384),
    sigma=20.0,
    threshold_px=15.0,
    max_instruments=1,
    dropout=0.3,
    augment_policy="rmit_heavy",
    train_sequences=(1, 2, 3),
    test_sequences=(1, 2, 3),
    seen_test_sequences=(1, 2, 3),
)

# Most annotated instruments in one frame of any split (a real EndoVis test frame carries
# three tool ids). Keypoint tensors in the input pipeline are padded to this many instruments.
MAX_ANNOTATED_INSTRUMENTS = 3

SPECS = {ENDOVIS: ENDOVIS_SPEC, RMIT: RMIT_SPEC}
# Network input (height, width) of Table 2's RMIT bounding-box crops (the supplementary).
CROP_INPUT_SIZE = (128, 128)


def get_spec(name: str) -> DatasetSpec:
    """The DatasetSpec of ``name``; raises ValueError listing the known datasets."""
    try:
        return SPECS[name]
    except KeyError:
        raise ValueError(f"unknown dataset {name!r}; expected one of {DATASETS}") from None


def with_joints(spec: DatasetSpec, names) -> DatasetSpec:
    """``spec`` restricted to the joints ``names`` (kept in ``spec``'s order).

    Limbs between kept joints are kept (renumbered); others are dropped. E.g. RMIT's 3-point
    annotation (tips and shaft) of Tables 2 and 10. Raises ValueError for unknown names.
    """
    keep = sorted({spec.joint_index(n) for n in names})
    if not keep:
        raise ValueError("with_joints needs at least one joint name")
    new = {old: k for k, old in enumerate(keep)}
    limbs = tuple((new[a], new[b]) for a, b in spec.limbs if a in new and b in new)
    return dataclasses.replace(spec, joint_names=tuple(spec.joint_names[i] for i in keep),
                               limbs=limbs)
