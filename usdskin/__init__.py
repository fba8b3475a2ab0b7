"""usdskin: track skin sliding over a performance-capture body in plates, write it as USD.

The public API is the names in ``__all__``; every other module is internal. They are
imported lazily (PEP 562), so ``import usdskin`` stays cheap: it imports neither ``pxr``
nor the tracker, only makes the ``SkinTrackingAPI`` schema known to OpenUSD (see
:mod:`usdskin.usd.schema`), so ``usdskin plugin-path`` is fast and a DCC can import usdskin
before or after ``pxr``.

Examples
--------
>>> import usdskin
>>> summary = usdskin.track_shot("shot.usda", overrides={"lambda_": 0.2})  # doctest: +SKIP
>>> usdskin.TrackingConfig().eq5_solver
'gauss-newton'
"""

from __future__ import annotations

import importlib

from usdskin._version import __version__
from usdskin.usd.schema import register_schema_plugin

register_schema_plugin()

#: public name -> the internal module that defines it
_LAZY = {
    "track_shot": "pipeline",
    "TrackSummary": "runs.run_record",
    "RequestSummary": "runs.run_record",
    "TrackingConfig": "config",
    "RunOptions": "config",
    "Setting": "config",
    "PRESETS": "config",
    "settings": "config",
    "UsdSkinError": "errors",
    "UsageError": "errors",
    "ShotError": "errors",
    "MediaError": "errors",
    "OutputError": "errors",
    "SCHEMA_NAME": "usd.schema",
    "ensure_schema_registered": "usd.schema",
    "schema_properties": "usd.schema",
    "plugin_dir": "usd.schema",
    "plugin_path_setting": "usd.schema",
}

__all__ = ["__version__", "register_schema_plugin", *_LAZY]


def __getattr__(name: str) -> object:
    """Import a public name's module on first use (PEP 562)."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'usdskin' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
