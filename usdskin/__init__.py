"""usdskin: track skin sliding over a performance-capture body in plates, write it as USD.

Importing the package makes the ``SkinTrackingAPI`` schema known to OpenUSD (see
:mod:`usdskin.schema`) without importing ``pxr`` itself, so ``usdskin plugin-path``
stays cheap and a DCC can import usdskin before or after ``pxr``.
"""

from ._version import __version__
from .schema import register_schema_plugin

register_schema_plugin()

__all__ = ["__version__", "register_schema_plugin"]
