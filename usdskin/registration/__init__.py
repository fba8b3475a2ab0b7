"""Image registration of the skin: the lattice (control grid), its banded solve, the mesh
registration against the plate, the reference's alignment to the body.
"""
