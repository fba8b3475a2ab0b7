"""Every tracking setting in one table: a frozen dataclass whose fields say everything about them.

Each field of :class:`TrackingConfig` carries a :class:`Setting` in its metadata: the name
``usdskin track --set NAME=VALUE`` takes, the request's ``skinTracking:*`` property, the USD
type, the choices or range, and the help with its units. The command line, the shot reader,
the layer writer's record, the farm job and ``schemas/schema.usda`` (checked by
tests/test_schema.py) all come from this table, and :meth:`TrackingConfig.__post_init__` is the
one place that validates a value. :class:`RunOptions` is a second, smaller table of the same
kind for what changes how a run is carried out but never its result (checkpoints, clips, the
motion-vector cache), given the same way and not recorded.

The values come, in increasing priority, from the schema's fallbacks, the request prim's
``skinTracking:*`` attributes, a preset and the command line. The output prim's
``SkinTrackingAPI`` records the resolved settings, so a result says how it was made.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from usdskin.errors import UsageError

BODY_MAPS = ("raycast", "linear", "natural")
PREDICTIONS = ("body", "flow")
CORRECTIONS = ("mesh", "flow")
#: Eq. 5 solvers (:func:`usdskin.tracking.reconstruct.solve_eq5`): Gauss-Newton, or the paper's
#: per-vertex quasi-Newton minimisation.
EQ5_SOLVERS = ("gauss-newton", "bfgs")
#: What a reference skin off the body at the first tracked frame gets: ``register`` aligns it
#: to the body first (:mod:`usdskin.registration.reference_alignment`), ``strict`` refuses the shot.
REFERENCE_ALIGNMENTS = ("register", "strict")
#: ``flow_scale`` of 0 (the default) means "from the plate size": :func:`auto_flow_scale`.
AUTO_FLOW_SCALE = 0.0
#: The longest plate side, in pixels, that the automatic flow scale registers at full
#: resolution. Measured in docs/speed.md ("2K and 4K plates"): 2048 px plates track best at
#: full resolution, 2304 px and wider ones at half (at full resolution a frame's slide
#: outruns the registration's reach, which has no coarse-to-fine pyramid).
AUTO_FLOW_PIXELS = 2048


def _finite_at_least(low: float) -> Callable[[Any], bool]:
    return lambda v: low <= v < math.inf


@dataclass(frozen=True)
class Setting:
    """How one setting is named, typed, bounded and explained, everywhere it appears.

    Parameters
    ----------
    name
        The name ``--set NAME=VALUE`` and ``--list-settings`` use (the field's, without a
        trailing underscore).
    prop
        The property on the request and the output prim, without ``skinTracking:``; empty for
        a setting that has none.
    usd_type
        The property's ``Sdf`` value type name (``token``, ``float``, ``int``, ``bool``,
        ``int2``, ``asset``).
    help
        One line for ``--list-settings``, with the unit.
    choices
        The values a token takes (empty: any, e.g. a flow backend checked by name elsewhere).
    range
        The valid values in words, as errors and ``--list-settings`` say them.
    valid
        Whether a value lies in ``range``.
    flag
        The ``usdskin track`` option that sets it directly, if it has one.
    recorded
        Whether the output prim records it from the table (the frame range and the landmarks
        model are recorded as used, by the writer itself).
    """

    name: str
    prop: str
    usd_type: str
    help: str
    choices: tuple[str, ...] = ()
    range: str = ""
    valid: Callable[[Any], bool] | None = None
    flag: str | None = None
    recorded: bool = True

    def describe(self) -> str:
        """The valid values in words: the choices or the range."""
        return " | ".join(self.choices) if self.choices else self.range

    def parse(self, text: str) -> object:
        """The value of ``text`` (as given to ``--set``), of this setting's type; raises
        :class:`UsageError` in one line when it is not one."""
        t = text.strip()
        try:
            if self.usd_type == "bool":
                low = t.lower()
                if low in ("1", "true", "yes", "on"):
                    return True
                if low in ("0", "false", "no", "off"):
                    return False
                raise ValueError
            if self.usd_type == "int":
                if self.name == "clip_frames" and t.lower() == "auto":
                    return None
                return int(t)
            if self.usd_type == "float":
                if self.name == "flow_scale" and t.lower() == "auto":
                    return AUTO_FLOW_SCALE
                return float(t)
            if self.usd_type == "int2":
                a, b = t.split(":")
                return int(a), int(b)
        except ValueError:
            kind = _KINDS[self.usd_type]
            if self.name in ("flow_scale", "clip_frames"):
                kind = f"auto or {kind}"
            raise UsageError(f"--set {self.name}: {text!r} is not {kind}") from None
        return t

    def check(self, value: object) -> None:
        """Raise :class:`UsageError` naming the setting when ``value`` is not valid."""
        label = self.name.replace("_", " ")
        if not _TYPES[self.usd_type](value):
            raise UsageError(f"{label} must be {self.range or _KINDS[self.usd_type]}, got {value!r}")
        if self.usd_type == "int2" and value[1] < value[0]:  # type: ignore[index]
            raise UsageError(f"{label} {value[0]}:{value[1]} ends before it starts")  # type: ignore[index]
        if self.choices and value not in self.choices:
            raise UsageError(f"{label} {value!r} is not one of {', '.join(self.choices)}")
        if self.valid is not None and not self.valid(value):
            raise UsageError(f"{label} must be {self.range}, got {value}")


#: Whether a value is of a setting's type, by its USD type (a bool is no number here).
_TYPES: dict[str, Callable[[Any], bool]] = {
    "token": lambda v: isinstance(v, str),
    "asset": lambda v: isinstance(v, str),
    "bool": lambda v: isinstance(v, (bool, np.bool_)),
    "int": lambda v: isinstance(v, numbers.Integral) and not isinstance(v, (bool, np.bool_)),
    "float": lambda v: isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_)),
    "int2": lambda v: isinstance(v, tuple) and len(v) == 2
    and all(isinstance(x, numbers.Integral) for x in v),
}
_KINDS = {"bool": "true or false", "int": "an integer", "float": "a number", "int2": "A:B (two frames)",
          "token": "a name", "asset": "a path"}


def _setting(default: object, **meta: Any) -> Any:
    return field(default=default, metadata={"setting": Setting(**meta)})


@dataclass(frozen=True)
class TrackingConfig:
    """Settings of one tracking run: the table of settings (see the module docstring).

    The fields are in the order the output prim records them. Each field's ``Setting``
    (``dataclasses.fields(TrackingConfig)[i].metadata["setting"]``, or :func:`settings`)
    gives its name, property, type, range and help; ``usdskin track --list-settings``
    prints them.
    """

    flow: str = _setting(
        "dis", name="flow", prop="flow", usd_type="token", flag="--flow",
        range="a backend of `usdskin flows`",
        help="optical-flow backend for the predictive flow w_p and the corrective flow w_c")
    lambda_: float = _setting(
        0.1, name="lambda", prop="lambda", usd_type="float", range="a finite number >= 0",
        valid=_finite_at_least(0.0),
        help="λ of Eq. 5: weight of the body term (scene units²) against reprojection (px²)")
    drift_correction: bool = _setting(
        True, name="drift_correction", prop="driftCorrection", usd_type="bool", range="true | false",
        help="compute the corrective step w_c against the warped texture I*_t")
    body_map: str = _setting(
        "raycast", name="body_map", prop="bodyMap", usd_type="token", choices=BODY_MAPS,
        help="how M_t lifts pixels to the body: exact ray cast, or the paper's interpolations")
    correction_iterations: int = _setting(
        2, name="correction_iterations", prop="correctionIterations", usd_type="int", range="an integer >= 1",
        valid=lambda v: v >= 1, help="warp-and-correct passes per frame")
    prediction: str = _setting(
        "body", name="prediction", prop="prediction", usd_type="token", choices=PREDICTIONS,
        help="u*_t: each vertex follows the body from t-1 (keeping its slide), or plate-to-plate flow")
    correction: str = _setting(
        "mesh", name="correction", prop="correction", usd_type="token", choices=CORRECTIONS,
        help="w_c: the atlas registered to the plate on the skin mesh, or the flow backend (the paper's)")
    smoothness: float = _setting(
        15.0, name="smoothness", prop="smoothness", usd_type="float", range="a finite number >= 0",
        valid=_finite_at_least(0.0),
        help="mesh registration's α, relative to the data weight per unknown (dimensionless)")
    significance: float = _setting(
        1.0, name="significance", prop="significance", usd_type="float", range="a finite number >= 0",
        valid=_finite_at_least(0.0),
        help="keep a registration pass only if it beats fitting noise by K standard deviations")
    grid_spacing: float = _setting(
        10.0, name="grid_spacing", prop="gridSpacing", usd_type="float",
        range="a finite number of pixels >= 0", valid=_finite_at_least(0.0),
        help="px of the registered image between the registration's lattice nodes (0: one per vertex)")
    refine_edge: float = _setting(
        4.0, name="refine_edge", prop="refineEdge", usd_type="float",
        range="0 (off) or a finite number of pixels >= 1", valid=lambda v: v == 0.0 or 1.0 <= v < math.inf,
        help="split the skin's triangles internally to median edges of at most this many px (0: off)")
    flow_scale: float = _setting(
        AUTO_FLOW_SCALE, name="flow_scale", prop="flowScale", usd_type="float",
        range="0 (from the plate size) or in (0, 1]", valid=lambda v: 0.0 <= v <= 1.0,
        help="fraction of the plate's resolution the flows and registration run at (0 or auto: "
             f"1 up to {AUTO_FLOW_PIXELS} px, 0.5 for 4K)")
    eq5_solver: str = _setting(
        "gauss-newton", name="eq5_solver", prop="eq5Solver", usd_type="token", choices=EQ5_SOLVERS,
        help="Eq. 5's solver: Gauss-Newton, or the paper's per-vertex quasi-Newton (slower)")
    reference_alignment: str = _setting(
        "register", name="reference_alignment", prop="referenceAlignment", usd_type="token",
        choices=REFERENCE_ALIGNMENTS,
        help="a reference skin off the body: aligned to it first, or refused (exit 3)")
    frame_range: tuple[int, int] | None = _setting(
        None, name="frame_range", prop="frameRange", usd_type="int2", flag="--frames", recorded=False,
        range="A:B, A <= B",
        help="first and last frame tracked, inclusive (default: the stage's range)")
    landmarks_model: str | None = _setting(
        None, name="landmarks_model", prop="landmarks:model", usd_type="asset", flag="--landmarks-model",
        recorded=False, range="a model file",
        help="eyelid-margin model (`usdskin landmarks train`): bound vertices follow its margins")
    landmarks_radius: float = _setting(
        12.0, name="landmarks_radius", prop="landmarks:radius", usd_type="float", recorded=False,
        range="a finite number of px > 0", valid=lambda v: 0.0 < v < math.inf,
        help="falloff radius around the landmark-bound vertices, px of the first plate")

    def __post_init__(self) -> None:
        for f, s in settings():
            value = getattr(self, f.name)
            if value is None:
                continue
            s.check(value)

    def at_plate_size(self, width: int, height: int) -> TrackingConfig:
        """This configuration for plates of ``width`` × ``height`` pixels: an automatic flow
        scale (``0``) becomes :func:`auto_flow_scale`'s; anything else is kept."""
        if self.flow_scale != AUTO_FLOW_SCALE:
            return self
        return dataclasses.replace(self, flow_scale=auto_flow_scale(width, height))

    def replace(self, **changes: object) -> TrackingConfig:
        """A copy with ``changes`` applied (``None`` values are ignored), validated again."""
        return dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None})


@dataclass(frozen=True)
class RunOptions:
    """How a run is carried out, never what it computes: not recorded, not fingerprinted.

    Given like the settings (``--set NAME=VALUE``) and listed beside them.
    """

    checkpoint_every: int = _setting(
        25, name="checkpoint_every", prop="", usd_type="int", range="an integer >= 0",
        valid=lambda v: v >= 0, recorded=False,
        help="save progress every N frames beside the output, for --resume (0: never)")
    clip_frames: int | None = _setting(
        None, name="clip_frames", prop="", usd_type="int", range="auto or an integer >= 0",
        valid=lambda v: v >= 0, recorded=False,
        help="stream the samples to value clips of N frames in OUT.clips/ (0: all in the layer; "
             "auto: clips of 100 above 250 frames)")
    vectors: str | None = _setting(
        None, name="vectors", prop="", usd_type="asset", range="a folder", recorded=False,
        help="motion-vector cache (`usdskin vectors`) that prediction flow reads instead of computing")

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if value is not None:
                f.metadata["setting"].check(value)


#: Named sets of settings (``usdskin track --preset``); settings given beside one win over it.
#: ``fast`` gives up some accuracy for speed (docs/speed.md and docs/accuracy.md measure
#: both); ``paper`` is the paper's pipeline, its per-vertex quasi-Newton Eq. 5 included.
PRESETS: dict[str, dict[str, object]] = {
    "default": {},
    "fast": {"refine_edge": 0.0, "grid_spacing": 8.0, "flow_scale": 0.5, "correction_iterations": 1,
             "significance": 3.0},
    "paper": {"prediction": "flow", "correction": "flow", "flow": "deepflow", "body_map": "natural",
              "refine_edge": 0.0, "correction_iterations": 1, "eq5_solver": "bfgs"},
}


def settings(table: type = TrackingConfig) -> Iterator[tuple[dataclasses.Field, Setting]]:
    """Each field of ``table`` (:class:`TrackingConfig` or :class:`RunOptions`) with its
    :class:`Setting`, in the table's order."""
    for f in dataclasses.fields(table):
        yield f, f.metadata["setting"]


def _by_name() -> dict[str, tuple[type, str, Setting]]:
    return {s.name: (table, f.name, s) for table in (TrackingConfig, RunOptions) for f, s in settings(table)}


def parse_assignments(items: list[str] | None) -> tuple[dict[str, object], dict[str, object]]:
    """``--set NAME=VALUE`` items as ``(TrackingConfig fields, RunOptions fields)``, each
    value parsed and checked; a bad name or value is one :class:`UsageError`."""
    table = _by_name()
    tracking: dict[str, object] = {}
    run: dict[str, object] = {}
    for item in items or []:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or name not in table:
            what = f"unknown setting {name!r}" if sep else f"{item!r} is not NAME=VALUE"
            raise UsageError(f"--set: {what} (`usdskin track --list-settings` lists them)")
        owner, key, s = table[name]
        value: object = s.parse(text)
        if value is not None:
            try:
                s.check(value)
            except UsageError as exc:
                raise UsageError(f"--set {name}: {exc}") from None
        (run if owner is RunOptions else tracking)[key] = value
    return tracking, run


def format_value(s: Setting, value: object) -> str:
    """``value`` as ``--set`` reads it back (:meth:`Setting.parse`), exactly."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if s.usd_type == "int2":
        return f"{value[0]}:{value[1]}"  # type: ignore[index]
    return str(value)


def to_assignments(overrides: dict[str, object]) -> list[str]:
    """``TrackingConfig`` field overrides as ``NAME=VALUE`` items for ``--set``, in the table's
    order (what a farm job bakes into its commands)."""
    return [f"{s.name}={format_value(s, overrides[f.name])}" for f, s in settings()
            if overrides.get(f.name) is not None]


def format_table() -> str:
    """The table of settings as ``usdskin track --list-settings`` prints it."""
    rows = []
    tables = (("tracking settings (recorded; skinTracking:PROPERTY on a request)", TrackingConfig),
              ("run options (not recorded: the result is the same)", RunOptions))
    for title, table in tables:
        rows.append(title + ":")
        defaults = table()
        for f, s in settings(table):
            default = getattr(defaults, f.name)
            shown = "auto" if default is None and s.name == "clip_frames" else (
                "none" if default is None else format_value(s, default))
            where = f"  skinTracking:{s.prop}" if s.prop else ""
            flag = f"  (also {s.flag})" if s.flag else ""
            rows.append(f"  {s.name} = {shown}  [{s.describe()}]{where}{flag}")
            rows.append(f"      {s.help}")
    rows.append("presets (--preset): " + "; ".join(
        f"{name}: {', '.join(to_assignments(values)) or 'the defaults'}" for name, values in PRESETS.items()))
    return "\n".join(rows)


def auto_flow_scale(width: int, height: int) -> float:
    """The flow scale for plates of ``width`` × ``height`` when none is given: 1 up to
    :data:`AUTO_FLOW_PIXELS` on the long side, else the largest power-of-two fraction that
    brings it within (0.5 for 4K, 0.25 for 8K). Powers of two keep the area-averaged plate
    an exact mean of whole pixel blocks."""
    scale, side = 1.0, max(int(width), int(height))
    while side * scale > AUTO_FLOW_PIXELS:
        scale *= 0.5
    return scale
