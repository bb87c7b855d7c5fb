"""The algorithms: manifold maths, basis model, enBIP, image features, segmentation, scan policy.

`learner` is numpy/torch/OpenCV only; it never imports `sim` or `server`.
"""
