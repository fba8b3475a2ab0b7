"""Cameras, lenses and meshes: projection, the body surface and its view from the camera, the body
map, rasterisation, mesh refinement.
"""
