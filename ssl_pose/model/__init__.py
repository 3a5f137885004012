"""DAU-Net (``dau_net``), its layers (``layers``) and import of original TF1 checkpoints.

Saving and loading model directories is ``ssl_pose.run_dir``'s."""
from ssl_pose.model.dau_net import attention_model, build_dau_net
from ssl_pose.model.layers import (
    RLReLU,
    check_input_size,
    dropout_seed_variables,
    sample_rlrelu_slope,
    set_dropout_seed,
    set_rlrelu_slope,
)
from ssl_pose.model.original_checkpoint import LoadReport, load_original_checkpoint

__all__ = [
    "LoadReport",
    "RLReLU",
    "attention_model",
    "build_dau_net",
    "check_input_size",
    "dropout_seed_variables",
    "load_original_checkpoint",
    "sample_rlrelu_slope",
    "set_dropout_seed",
    "set_rlrelu_slope",
]
