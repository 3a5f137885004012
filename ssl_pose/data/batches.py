"""How a semi-supervised batch is split: ``int(labelled_fraction * batch)`` labelled samples and
the rest unlabelled (mean teacher, VAT) or pseudo-labelled (docs/method.md section 6: batch 5 =
4 + 1). The one statement of that rule; the training settings and the input pipeline use it."""
from __future__ import annotations


def split_batch(batch_size: int, labelled_fraction: float) -> tuple[int, int]:
    """``(labelled, other)`` sample counts of one mixed batch; ValueError naming both values
    when either count would be below 1."""
    n_labelled = int(labelled_fraction * batch_size)
    n_other = batch_size - n_labelled
    if n_labelled < 1 or n_other < 1:
        raise ValueError(
            f"batch_size={batch_size} is too small for labelled_fraction={labelled_fraction}: "
            f"a batch would hold int({labelled_fraction} * {batch_size}) = {n_labelled} labelled "
            f"+ {n_other} unlabelled samples; both must be at least 1 (use batch_size >= 2; "
            "the paper uses 5 = 4 + 1)")
    return n_labelled, n_other
