"""The model half: DVGFormer and the RT-1 baseline, trained on the final manifest.

``data`` (windows), ``features`` (frozen backbones, feature cache), ``model`` (DVGFormer),
``baseline`` (RT-1), ``trainer`` (``pipeline train``), ``infer`` (decoding, chunking, the
simulator Policy), ``geometry`` (batched pose maths). docs/TRAINING.md is the tour.
"""
