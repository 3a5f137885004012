"""Training: one custom loop (``loop``) and four methods that differ only in their loss.

``settings`` holds the hyperparameters (paper defaults), ``methods`` the registry of methods,
``task`` the method interface, ``supervised`` / ``mean_teacher`` / ``vat`` / ``pseudo_label``
the methods, ``actions`` the loop's periodic work, ``data`` the input stream of each method,
``schedules`` the ramp-up and learning rates, ``ema`` weight averages, ``checkpointing``
resumable and best checkpoints, ``resume`` the settings check of a resumed run,
``periodic_evaluation`` the metrics of ``LoopSettings.eval_every``, ``progress`` and
``summaries`` what a run reports.
"""
from ssl_pose.training.loop import NonFiniteLossError, TrainResult, model_config, train
from ssl_pose.training.methods import make_task
from ssl_pose.training.settings import TrainSettings, resolve

__all__ = ["NonFiniteLossError", "TrainResult", "TrainSettings", "make_task", "model_config",
           "resolve", "train"]
