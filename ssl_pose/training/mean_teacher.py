"""Mean teacher (Tarvainen & Valpola 2017) as the paper defines it (docs/method.md section 6).

The teacher is a second network of the student's architecture whose weights are the EMA of ALL
the student's weights (trainable and non-trainable), decay 0.95, updated after every optimizer
step and starting as a copy of the student. Loss = supervised + w(t) * xi * consistency, with
consistency the mean over all samples of the batch (labelled and unlabelled) of
MSE(teacher(x), student(x)), the teacher's output taken without gradient, and w(t) the sigmoid
ramp-up ``exp(-5 (1 - t/T)^2)``, T = 20,000 steps.

Both networks run in training mode, as in Tarvainen & Valpola's implementation: independent
dropout masks, and the same RLReLU slope (the loop sets the step's slope in both). The original
code never ran its EMA update and its teacher's main convolutions were fresh variables, so its
teacher was a frozen random network; that is not reproduced.
"""
from __future__ import annotations

import tensorflow as tf

from ssl_pose.training import methods
from ssl_pose.training.ema import WeightEMA
from ssl_pose.training.schedules import sigmoid_rampup
from ssl_pose.training.task import TOTAL, Task, batch_mean, per_sample_mse


class MeanTeacherTask(Task):
    method = methods.get(methods.MEAN_TEACHER)

    def build(self, model, model_fn):
        self.teacher = model_fn()
        self.teacher.trainable = False
        self.ema = WeightEMA(model, self.method_settings.ema_decay, target=self.teacher)

    def checkpoint_items(self):
        return {"teacher": self.teacher}

    def slope_models(self, model):
        return [model, self.teacher]

    def rampup(self, step) -> tf.Tensor:
        return sigmoid_rampup(step, self.method_settings.rampup_steps)

    def compute_losses(self, model, batch, step, seed):
        predictions = tf.cast(model(batch["image"], training=True), tf.float32)
        teacher = tf.stop_gradient(
            tf.cast(self.teacher(batch["image"], training=True), tf.float32))
        supervised = self.supervised_loss(predictions, batch)
        consistency = batch_mean(per_sample_mse(teacher, predictions))
        weight = self.rampup(step) * self.method_settings.consistency
        total = supervised + weight * consistency
        terms = {"supervised": supervised, "consistency": consistency, TOTAL: total}
        return terms, predictions

    def scalars(self, step):
        return {"rampup_weight": self.rampup(step),
                "consistency_weight": self.rampup(step) * self.method_settings.consistency}

    def after_optimizer_step(self):
        self.ema.update()
