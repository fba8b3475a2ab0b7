"""A run's files and bookkeeping: checkpoints, fingerprints and run records, output files and
locks, progress, timing, the compiled-kernel cache.
"""
