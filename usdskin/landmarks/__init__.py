"""Eyelid margins (paper, Sec. III-A): annotations, the PCA + network regressor, and the
track-time constraint that makes bound skin vertices follow the predicted margins.

Numpy, OpenCV and OpenImageIO only; nothing here imports ``pxr`` (the shot reader reads
the binding, the layer writer records it). See docs/landmarks.md.
"""
