"""DAU-Net (``dau_net``), its layers (``layers``) and import of original TF1 checkpoints."""
from ssl_pose.model.dau_net import (
    attention_model,
    build_dau_net,
    build_from_model_dir,
    load_model,
    load_model_config,
    resolve_checkpoint,
    restore_weights,
    save_model_config,
)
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
    "build_from_model_dir",
    "check_input_size",
    "dropout_seed_variables",
    "load_model",
    "load_model_config",
    "load_original_checkpoint",
    "resolve_checkpoint",
    "restore_weights",
    "sample_rlrelu_slope",
    "save_model_config",
    "set_dropout_seed",
    "set_rlrelu_slope",
]
