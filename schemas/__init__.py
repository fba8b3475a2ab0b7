"""The usdSkin schema library: source here, installed as ``usdskin.schemas``.

This top-level ``schemas/`` folder is the source of the codeless ``SkinTrackingAPI``
schema: ``schema.usda`` is edited by hand, ``generatedSchema.usda`` and
``plugInfo.json`` are written from it by ``generate.py`` (usd-core's usdGenSchema
plus a documented fix-up) and committed. ``pyproject.toml`` maps the folder to the
subpackage ``usdskin.schemas`` and ships the ``*.usda`` and ``*.json`` files with it,
so the installed folder is an OpenUSD plugin folder that :mod:`usdskin.usd.schema` finds
with ``importlib.resources`` and registers.
"""
