"""Web tool to label reconstructions: the clip's video beside its 3D camera path.

``pipeline annotate --workdir w`` samples reconstructions across the UKF-score range,
serves the page on 127.0.0.1 and appends labels to ``w/labels.parquet``, which
``pipeline calibrate --labels`` reads.
"""
