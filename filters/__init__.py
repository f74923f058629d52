"""Estimator backends: EKFs (``ekf``, ``ekf_augmented``) and the meta-filter (``meta_filter``)."""
