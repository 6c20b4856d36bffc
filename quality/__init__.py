"""Is a reconstructed camera path plausible? The paper's UKF filter, its rules and the
calibration of its threshold from labels. Used by the ukf-score and ukf-threshold
stages, ``pipeline score-trajectory``, ``pipeline calibrate`` and the annotator."""
