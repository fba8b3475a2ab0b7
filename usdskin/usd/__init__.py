"""USD in and out: the schema, reading shots, writing result layers and value clips, UsdSkel
skinning. The only package (with ``synthetic``) that imports ``pxr``.
"""
