"""Algorithm 1 on numpy arrays: prediction, drift correction, reconstruction through the body (Eq.
5), per-frame quality.
"""
