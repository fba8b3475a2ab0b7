"""One registry of flow backends: built-ins, studio plug-ins and in-process registrations.

Modelled on OpenTimelineIO's plug-in manifest. Sources, each a mapping from a backend name
to something that makes a :class:`~usdskin.flow.base.FlowBackend`:

1. **Built-ins** (:data:`BUILTINS`): ``"module:Class"`` strings, imported on first
   :func:`get_backend` of that name, so ``import usdskin.flow`` and :func:`available` import
   neither OpenCV nor :mod:`usdskin.flow.opencv_backends`.
2. **Entry points** in the group :data:`ENTRY_POINT_GROUP` of any installed distribution,
   e.g. in a studio package's ``pyproject.toml``::

       [project.entry-points."usdskin.flow_backends"]
       raft = "studio_flow.raft:RaftBackend"

3. **The environment variable** :data:`ENV_VAR`, ``"name=module:attr,name2=module:attr"``,
   for a plug-in that is not installed as a distribution.
4. :func:`register`, for code in the same process.

Each plug-in object is a ``FlowBackend`` subclass or a callable that returns a
``FlowBackend``; its keyword arguments are the backend's parameters. A later source
replaces an earlier one's backend of the same name (with a warning), but no plug-in may
take a built-in's name: a result recorded as ``dis`` was made by OpenCV's DIS, with the
parameters recorded next to it. Plug-ins (2, 3) are
loaded once, the first time the registry is consulted: one that fails to import, is not
a backend, or would shadow a built-in name is reported with one ``logging`` warning and
skipped, and never stops the built-ins from working. Keep the module an entry point names
light; import heavy dependencies inside the backend's methods.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import inspect
import logging
import os
import re
from collections.abc import Callable
from typing import Any

from usdskin.errors import UsageError
from usdskin.flow.base import FlowBackend

logger = logging.getLogger("usdskin.flow")

ENTRY_POINT_GROUP = "usdskin.flow_backends"
ENV_VAR = "USDSKIN_FLOW_BACKENDS"

#: name -> "module:attribute" of the built-in backends (imported lazily).
BUILTINS: dict[str, str] = {
    "dis": "usdskin.flow.opencv_backends:DISBackend",
    "deepflow": "usdskin.flow.opencv_backends:DeepFlowBackend",
    "tvl1": "usdskin.flow.opencv_backends:TVL1Backend",
    "farneback": "usdskin.flow.opencv_backends:FarnebackBackend",
    "rlof": "usdskin.flow.opencv_backends:RLOFBackend",
    "klt": "usdskin.flow.opencv_backends:KLTBackend",
}

Factory = Callable[..., FlowBackend]
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_.-]*\Z")

#: name -> factory, or "module:attr" not yet imported (built-ins only)
_entries: dict[str, Factory | str] = {}
#: name -> where it came from, for messages
_sources: dict[str, str] = {}
_loaded = False


def _import_target(target: str) -> Any:
    module_name, sep, attr = target.partition(":")
    if not sep or not module_name or not attr:
        raise ValueError(f"{target!r} is not of the form module:attribute")
    obj: Any = importlib.import_module(module_name)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def _check_factory(obj: Any) -> Factory:
    if isinstance(obj, type):
        if not issubclass(obj, FlowBackend):
            raise TypeError(f"{obj.__module__}.{obj.__qualname__} is not a FlowBackend subclass")
    elif not callable(obj):
        raise TypeError(f"{obj!r} is neither a FlowBackend subclass nor a callable")
    return obj


def _one_line(error: BaseException) -> str:
    return " ".join(f"{type(error).__name__}: {error}".split())


def _add_plugin(name: str, source: str, load: Callable[[], Any]) -> None:
    """Load one plug-in and add it, or log why it is skipped."""
    if not _NAME.match(name):
        logger.warning("skipping flow backend plug-in %r from %s: not a valid name", name, source)
        return
    if name in BUILTINS:
        logger.warning(
            "skipping flow backend plug-in %r from %s: %r is a built-in", name, source, name
        )
        return
    try:
        factory = _check_factory(load())
    except Exception as error:  # a plug-in may fail in any way; it must not stop the others
        logger.warning(
            "skipping flow backend plug-in %r from %s: %s", name, source, _one_line(error)
        )
        return
    if name in _entries:
        logger.warning(
            "flow backend plug-in %r from %s replaces the one from %s", name, source, _sources[name]
        )
    _entries[name] = factory
    _sources[name] = source


def _env_plugins(value: str) -> list[tuple[str, str]]:
    pairs = []
    for item in (part.strip() for part in value.split(",")):
        if not item:
            continue
        name, sep, target = item.partition("=")
        if not sep:
            logger.warning("skipping %s entry %r: not of the form name=module:attr", ENV_VAR, item)
            continue
        pairs.append((name.strip(), target.strip()))
    return pairs


def _ensure_loaded() -> None:
    global _loaded
    if _loaded:
        return
    _loaded = True
    for name, target in BUILTINS.items():
        _entries.setdefault(name, target)
        _sources.setdefault(name, "usdskin")
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        dist = getattr(ep, "dist", None)
        where = f"entry point {ep.value}" + (f" ({dist.name})" if dist is not None else "")
        _add_plugin(ep.name, where, ep.load)
    for name, target in _env_plugins(os.environ.get(ENV_VAR, "")):
        _add_plugin(name, f"{ENV_VAR} {target}", lambda target=target: _import_target(target))


def refresh() -> None:
    """Find the plug-ins again (after installing one); :func:`register`-ed backends stay."""
    global _loaded
    keep = {n: f for n, f in _entries.items() if _sources.get(n) == "register()"}
    _entries.clear()
    _sources.clear()
    _loaded = False
    _ensure_loaded()
    for name, factory in keep.items():
        _entries[name] = factory
        _sources[name] = "register()"


def available() -> list[str]:
    """Names of every usable flow backend, sorted; imports no built-in backend module."""
    _ensure_loaded()
    return sorted(_entries)


def register(name: str, factory: Factory, *, replace: bool = False) -> None:
    """Add a backend for this process: ``factory(**params)`` must return a ``FlowBackend``.

    ``factory`` is a ``FlowBackend`` subclass or a callable. An existing name (a built-in
    included) is replaced only with ``replace=True``; otherwise UsageError.
    """
    _ensure_loaded()
    if not isinstance(name, str) or not _NAME.match(name):
        raise UsageError(f"flow backend name {name!r} is not a valid name")
    try:
        factory = _check_factory(factory)
    except TypeError as error:
        raise UsageError(f"cannot register flow backend {name!r}: {error}") from None
    if name in _entries and not replace:
        raise UsageError(
            f"flow backend {name!r} already exists (from {_sources[name]}); pass replace=True"
        )
    _entries[name] = factory
    _sources[name] = "register()"


def get_backend(name: str, **params: Any) -> FlowBackend:
    """A new backend ``name`` made with ``params`` (its constructor keywords).

    Raises
    ------
    UsageError
        ``name`` is unknown (the message lists the available names), its module fails to
        import, ``params`` do not fit its signature, or it does not make a FlowBackend.
    """
    _ensure_loaded()
    if not isinstance(name, str) or name not in _entries:
        raise UsageError(f"unknown flow backend {name!r}; available: {', '.join(available())}")
    entry = _entries[name]
    if isinstance(entry, str):
        try:
            entry = _entries[name] = _check_factory(_import_target(entry))
        except Exception as error:
            raise UsageError(
                f"flow backend {name!r} ({entry}) failed to load: {_one_line(error)}"
            ) from error
    try:
        inspect.signature(entry).bind(**params)
    except TypeError as error:
        raise UsageError(f"flow backend {name!r} does not take {sorted(params)}: {error}") from None
    except ValueError:  # no signature to inspect (a builtin callable): let the call decide
        pass
    backend = entry(**params)
    if not isinstance(backend, FlowBackend):
        raise UsageError(
            f"flow backend {name!r} ({_sources[name]}) made a {type(backend).__name__}, "
            "not a FlowBackend"
        )
    if not backend.name:
        backend.name = name
    return backend
