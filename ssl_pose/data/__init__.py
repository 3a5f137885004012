"""Data: annotation loaders, the synthetic stand-in, targets, augmentation, tf.data pipelines."""
