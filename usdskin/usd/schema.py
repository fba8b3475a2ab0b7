"""Make OpenUSD know the ``SkinTrackingAPI`` schema that ships in ``usdskin.schemas``.

The schema is codeless: the installed folder of the subpackage ``usdskin.schemas``
holds ``plugInfo.json`` and ``generatedSchema.usda`` and is an OpenUSD plugin folder.
OpenUSD reads plugin folders into ``Usd.SchemaRegistry`` once, the first time the
registry is used; a folder registered later is loaded by ``Plug`` but its schemas stay
unknown to that process. Hence three ways in, cheapest first:

- ``import usdskin`` calls :func:`register_schema_plugin`, which works whenever the
  schema registry has not been used yet (usdskin imported before or after ``pxr``);
- :func:`ensure_schema_registered` checks that it worked and otherwise raises a
  :class:`~usdskin.errors.UsageError` that says what to set;
- a DCC or farm wrapper that uses OpenUSD before importing usdskin sets
  ``PXR_PLUGINPATH_NAME`` before it starts, with the line that
  :func:`plugin_path_setting` (``usdskin plugin-path``) prints without importing ``pxr``.

This module never imports ``pxr`` at import time. Property names, types, fallbacks and
allowed tokens are not repeated here: :func:`schema_properties` reads them from the
registered prim definition, so ``schemas/schema.usda`` is their only source.
"""

from __future__ import annotations

import functools
import importlib.resources
import os
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

from usdskin.errors import UsageError

#: The schema's identifier, as given to ``Usd.Prim.ApplyAPI``.
SCHEMA_NAME = "SkinTrackingAPI"
#: The environment variable OpenUSD reads plugin folders from, once, at start-up.
PLUGIN_PATH_VAR = "PXR_PLUGINPATH_NAME"
#: Shells :func:`plugin_path_setting` writes for (``bash``/``zsh`` use the ``sh`` form).
SHELLS = ("sh", "bash", "zsh", "csh", "tcsh", "powershell", "pwsh", "plain")


def plugin_dir() -> Path:
    """The installed folder of ``usdskin.schemas``: the one with ``plugInfo.json``.

    Found with ``importlib.resources``, so it is the site-packages folder for a normal
    install and the checkout's ``schemas/`` for an editable one. When usdskin is
    imported straight from a source checkout (the repository root on ``sys.path``, not
    installed), ``usdskin.schemas`` does not exist as a package and the checkout's
    top-level ``schemas/`` folder is used.
    """
    try:
        folder = importlib.resources.files("usdskin.schemas")
    except ModuleNotFoundError:
        checkout = Path(__file__).resolve().parents[2] / "schemas"
        if not (checkout / "plugInfo.json").is_file():
            raise
        return checkout
    if not isinstance(folder, Path):
        raise UsageError(
            f"usdskin.schemas is not a folder on disk ({folder!r}); OpenUSD can only "
            "load schema plugins from a folder: install usdskin unzipped"
        )
    return folder


def _path_entries(value: str) -> list[str]:
    return [entry for entry in value.split(os.pathsep) if entry]


def _same_folder(a: str, b: str) -> bool:
    return os.path.normcase(os.path.realpath(a)) == os.path.normcase(os.path.realpath(b))


def register_schema_plugin() -> None:
    """Register the schema plugin folder with OpenUSD, without importing ``pxr``.

    Prepends :func:`plugin_dir` to ``os.environ["PXR_PLUGINPATH_NAME"]`` (once; the
    variable also reaches child processes), which is enough while ``pxr`` has not been
    imported. When ``pxr`` is already imported, the folder is also registered with
    ``Plug.Registry().RegisterPlugins``. Either takes effect only if
    ``Usd.SchemaRegistry`` has not been used yet in this process; see
    :func:`ensure_schema_registered`. Safe to call any number of times.
    """
    folder = str(plugin_dir())
    entries = _path_entries(os.environ.get(PLUGIN_PATH_VAR, ""))
    if not any(_same_folder(folder, entry) for entry in entries):
        os.environ[PLUGIN_PATH_VAR] = os.pathsep.join([folder, *entries])
    if "pxr" in sys.modules:
        from pxr import Plug

        Plug.Registry().RegisterPlugins(folder)


def ensure_schema_registered() -> None:
    """Make sure ``Usd.SchemaRegistry`` knows ``SkinTrackingAPI``, or say how to fix it.

    Imports ``pxr``, registers the plugin folder if needed, then asks the registry.

    Raises
    ------
    UsageError
        When the registry was built before the folder was registered (OpenUSD was used
        before ``import usdskin``); the message names the ``PXR_PLUGINPATH_NAME`` value
        to start the process with.
    """
    register_schema_plugin()
    from pxr import Usd

    if Usd.SchemaRegistry().FindAppliedAPIPrimDefinition(SCHEMA_NAME) is not None:
        return
    raise UsageError(
        f"OpenUSD does not know {SCHEMA_NAME}: its schema registry was used before usdskin "
        f"registered {plugin_dir()}; start the process with "
        f"{PLUGIN_PATH_VAR}={os.environ.get(PLUGIN_PATH_VAR, '')} "
        "(usdskin plugin-path prints the line for your shell)"
    )


def plugin_path_setting(shell: str = "sh") -> str:
    """The shell line that puts the schema plugin folder on ``PXR_PLUGINPATH_NAME``.

    Pure Python, never imports ``pxr``: meant for ``eval "$(usdskin plugin-path)"`` in a
    DCC launcher or farm wrapper, before OpenUSD starts. The folder is prepended and any
    existing value kept.

    Parameters
    ----------
    shell
        ``sh`` (also ``bash``, ``zsh``): an ``export`` line; ``csh`` (``tcsh``): one
        ``setenv`` line for ``eval``; ``powershell`` (``pwsh``): an ``$env:`` assignment;
        ``plain``: the folder alone.

    Raises
    ------
    UsageError
        For a shell not in :data:`SHELLS`.
    """
    folder = str(plugin_dir())
    sep = os.pathsep
    var = PLUGIN_PATH_VAR
    if shell in ("sh", "bash", "zsh"):
        return f'export {var}={shlex.quote(folder)}"${{{var}:+{sep}${var}}}"'
    if shell in ("csh", "tcsh"):
        # csh expands variables before it evaluates an `if`, so an unset variable is
        # first set empty; a trailing separator is harmless (OpenUSD skips empty entries).
        return (
            f'if ( ! $?{var} ) setenv {var} ""; setenv {var} {shlex.quote(folder)}"{sep}${{{var}}}"'
        )
    if shell in ("powershell", "pwsh"):
        quoted = "'" + folder.replace("'", "''") + "'"
        return (
            f"$env:{var} = (@({quoted}) + @($env:{var} -split [IO.Path]::PathSeparator "
            f"| Where-Object {{ $_ }})) -join [IO.Path]::PathSeparator"
        )
    if shell == "plain":
        return folder
    raise UsageError(f"unknown shell {shell!r}: use one of {', '.join(SHELLS)}")


@dataclass(frozen=True)
class SchemaProperty:
    """One property of ``SkinTrackingAPI`` as the registered prim definition has it.

    ``type_name`` is the Sdf value type (``"float"``, ``"int2"``...) or ``"rel"``;
    ``fallback`` is ``None`` for relationships and attributes without one (an ``int2``
    comes back as a tuple); ``allowed_tokens`` is empty unless the schema lists some;
    ``doc`` is the registry's doc: usdGenSchema keeps the first sentence of the doc in
    ``schemas/schema.usda``, which states meaning, unit and range.
    """

    name: str
    type_name: str
    variability: str
    fallback: object
    allowed_tokens: tuple[str, ...]
    doc: str


@functools.cache
def schema_properties() -> dict[str, SchemaProperty]:
    """Every ``SkinTrackingAPI`` property by full name (``skinTracking:flow``...).

    Read from ``Usd.SchemaRegistry`` after :func:`ensure_schema_registered`, so it is
    exactly what the installed ``generatedSchema.usda`` says.
    """
    ensure_schema_registered()
    from pxr import Sdf, Usd

    definition = Usd.SchemaRegistry().FindAppliedAPIPrimDefinition(SCHEMA_NAME)
    props: dict[str, SchemaProperty] = {}
    for name in definition.GetPropertyNames():
        prop = definition.GetPropertyDefinition(name)
        doc = prop.GetDocumentation()
        if prop.IsRelationship():
            props[name] = SchemaProperty(name, "rel", "uniform", None, (), doc)
            continue
        attr = definition.GetAttributeDefinition(name)
        fallback = attr.GetFallbackValue()
        if isinstance(fallback, Sdf.AssetPath):
            fallback = fallback.path
        elif fallback is not None and not isinstance(fallback, (bool, int, float, str)):
            fallback = tuple(fallback)  # Gf vectors such as the int2 frame range
        uniform = attr.GetVariability() == Sdf.VariabilityUniform
        tokens = tuple(str(t) for t in (prop.GetMetadata("allowedTokens") or ()))
        props[name] = SchemaProperty(
            name,
            str(attr.GetTypeName()),
            "uniform" if uniform else "varying",
            fallback,
            tokens,
            doc,
        )
    return props
