"""Render-farm jobs: the Open Job Description job and the assembly of its chunks."""
