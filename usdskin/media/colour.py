"""Colour spaces of plates and textures, and their conversion through OpenColorIO.

The tracker reads every image as display-encoded grey (:mod:`usdskin.media.image_io`): the
values of a scene-linear Rec.709 image are sRGB-encoded, those of a display-encoded
(sRGB) image are used as they are. An image in any other space (a camera log such as
ARRI LogC3 or LogC4 or Sony S-Log3, ACEScct, or a scene-linear space with other primaries
such as ACEScg) is converted by OCIO to linear Rec.709 first, so that a log plate of a
scene reads as the linear EXR plate of the same scene would.

Where a space comes from (SHOT_FORMAT.md): for plates, ``skinTracking:platesColorSpace``,
else the first plate's ``oiio:ColorSpace``; for the texture, the bound ``UsdUVTexture``'s
``inputs:sourceColorSpace``, else the file's ``oiio:ColorSpace``; else the format rules of
:mod:`usdskin.media.image_io`. A name is looked up in the config ``$OCIO`` names, else in OCIO's
built-in ACES studio config, with its aliases and roles; ``UsdUVTexture``'s own tokens
``sRGB`` and ``raw`` need no config. A name the config does not have is an error, so a
log plate is never read as linear without a word.

The conversion uses the ``opencolorio`` package rather than OpenImageIO's own OCIO: that
binding's ``colorconvert`` takes the config by name, and each call costs 0.14 s even on an
8x8 image (measured; the config is loaded again). Here the CPU processors of a space (from
float and from half pixels) are built once per process, when the space is resolved, and
kept (:func:`processor`); OCIO lets go of Python's lock while it converts, so a conversion
on the plate read-ahead thread does not hold the tracker up.
"""

from __future__ import annotations

import glob
import os
import re
from dataclasses import dataclass

import numpy as np
import OpenImageIO as oiio
import PyOpenColorIO as ocio

from usdskin.errors import ShotError, UsageError
from usdskin.media.image_io import half_rgb, tag_linear

#: The config used when ``$OCIO`` is unset: OCIO's built-in ACES studio config (cameras' log
#: spaces included; the default ``cg`` config has none).
BUILTIN_CONFIG = "ocio://studio-config-latest"
#: Colour interop IDs (OCIO 2.5, also aliases in ACES configs) of the two spaces the tracker
#: reads without conversion: scene-linear Rec.709 and sRGB-encoded Rec.709.
LINEAR = "lin_rec709_scene"
SRGB = "srgb_rec709_scene"
_LINEAR_NAMES = (LINEAR, "lin_rec709", "Linear Rec.709 (sRGB)", "Utility - Linear - sRGB")
_SRGB_NAMES = (SRGB, "srgb_tx", "sRGB Encoded Rec.709 (sRGB)", "Utility - sRGB - Texture")
#: ``UsdUVTexture``'s ``sourceColorSpace`` tokens (also accepted by
#: ``skinTracking:platesColorSpace``): ``auto`` leaves it to the file; ``sRGB``: display-encoded;
#: ``raw``: the values as stored, which a renderer takes as linear.
AUTO, USD_SRGB, USD_RAW = "auto", "sRGB", "raw"
#: ``oiio:ColorSpace`` tags that OpenImageIO itself gives plain files (PNG, JPEG, the
#: generator's EXRs): read by the format rules, no config loaded.
_PLAIN_TAGS = frozenset({LINEAR, SRGB, "lin_rec709", "linear", "srgb", "srgb_tx"})
_UDIM = re.compile(r"<UDIM>", re.IGNORECASE)


@dataclass(frozen=True)
class ColourSpace:
    """How an image's pixels become what the tracker reads.

    name: the space as the config names it (its canonical name), or a ``UsdUVTexture``
    token. origin: the property or tag that named it. config: the OCIO config that
    resolved it (a file or a versioned ``ocio://`` URI); None for a token. convert: an OCIO
    processor takes the pixels to linear Rec.709. linear: the pixels, converted or not,
    are scene-linear Rec.709 (sRGB-encoded next) rather than display-encoded.
    Strings only, so that a request pickles and compares; the processor is
    :func:`processor`'s.
    """

    name: str
    origin: str
    config: str | None
    convert: bool
    linear: bool

    def apply(self, pixels: np.ndarray, half: bool = False) -> tuple[np.ndarray, bool]:
        """``(pixels, linear)`` for :func:`usdskin.media.image_io.to_display_grey`.

        ``pixels`` is ``(H, W, C)`` float32, converted in place when it is a contiguous RGB
        image (the caller's fresh read); the result is ``(H, W, 3)`` float32 linear Rec.709 (a
        grey image's one channel is taken as R, G and B, an alpha is dropped). ``half``: every
        value is a half float (a half EXR read to float), so OCIO's half-input processor runs,
        which looks each channel's curve up by the half's bits: 4-5x faster on 1024² log
        plates, and the grey within 4e-5 of the float path's (measured, docs/speed.md)."""
        if not self.convert:
            return pixels, self.linear
        assert self.config is not None
        if not half:
            c = pixels.shape[2]
            rgb = pixels[..., :3] if c >= 3 else np.repeat(pixels[..., :1], 3, axis=2)
            rgb = np.ascontiguousarray(rgb, np.float32)
            processor(self.config, self.name).applyRGB(rgb)
            return rgb, True
        src = half_rgb(pixels)
        h, w = src.shape[:2]
        out = np.empty((h, w, 3), np.float32)
        processor(self.config, self.name, half_input=True).apply(
            ocio.PackedImageDesc(src, w, h, 3, ocio.BIT_DEPTH_F16, 2, 6, 6 * w),
            ocio.PackedImageDesc(out, w, h, 3, ocio.BIT_DEPTH_F32, 4, 12, 12 * w))
        return out, True

    def record(self) -> dict[str, str]:
        """What the output records beside the name (``customData``)."""
        out = {"usdskin:from": self.origin}
        if self.config is not None:
            out["usdskin:config"] = self.config
        return out


_CONFIGS: dict[str, tuple[str, ocio.Config]] = {}
_PROCESSORS: dict[tuple[str, str, str, bool], ocio.CPUProcessor] = {}


def load_config() -> tuple[str, ocio.Config]:
    """The run's OCIO config and its identity: ``$OCIO``, else :data:`BUILTIN_CONFIG`.

    Loaded once per process. The identity is the file's absolute path, or the built-in
    config's versioned URI (``latest`` moves with OCIO releases; the output records which
    one it was). A missing or unreadable config is a :class:`UsageError` in one line."""
    given = os.environ.get("OCIO", "").strip() or BUILTIN_CONFIG
    return _config(given, from_env=given != BUILTIN_CONFIG)


def _config(given: str, from_env: bool = False) -> tuple[str, ocio.Config]:
    if given in _CONFIGS:
        return _CONFIGS[given]
    where = f"OCIO config {given}" + (" ($OCIO)" if from_env else "")
    if not given.startswith("ocio://") and not os.path.isfile(given):
        raise UsageError(f"{where} not found")
    try:
        config = ocio.Config.CreateFromFile(given)
        ident = ocio.ResolveConfigPath(given) if given.startswith("ocio://") else os.path.abspath(given)
    except ocio.Exception as exc:
        raise UsageError(f"{where} unreadable: {_one_line(exc)}") from None
    _CONFIGS[given] = _CONFIGS[ident] = (ident, config)
    return ident, config


def processor(config: str, name: str, to_linear: bool = True, half_input: bool = False) -> ocio.CPUProcessor:
    """The CPU processor from ``name`` to linear Rec.709 (``to_linear=False``: the other
    way), built on first use and kept for the process: one per run and space, not per frame.
    ``half_input``: for half-float pixels in, float32 out.

    A config without a linear Rec.709 space converts through its interchange role to the
    built-in studio config's (OCIO's ``GetProcessorFromConfigs``)."""
    key = (config, name, "to" if to_linear else "from", half_input)
    if key not in _PROCESSORS:
        _, cfg = _config(config)
        target = _find(cfg, _LINEAR_NAMES)
        if target is not None:
            proc = cfg.getProcessor(name, target) if to_linear else cfg.getProcessor(target, name)
        else:
            _, builtin = _config(BUILTIN_CONFIG)
            proc = (ocio.Config.GetProcessorFromConfigs(cfg, name, builtin, LINEAR) if to_linear
                    else ocio.Config.GetProcessorFromConfigs(builtin, LINEAR, cfg, name))
        _PROCESSORS[key] = (proc.getOptimizedCPUProcessor(ocio.BIT_DEPTH_F16, ocio.BIT_DEPTH_F32,
                                                          ocio.OPTIMIZATION_DEFAULT)
                            if half_input else proc.getDefaultCPUProcessor())
    return _PROCESSORS[key]


def resolve(given: str, origin: str, where: str) -> ColourSpace:
    """The space ``given`` names (a config's name, alias or role, or ``sRGB``/``raw``).

    ``origin`` is the property or tag that named it and ``where`` the prim or file, for
    the record and for the one-line :class:`ShotError` when the config lacks the name."""
    if given == USD_SRGB:
        return ColourSpace(USD_SRGB, origin, None, convert=False, linear=False)
    if given == USD_RAW:
        return ColourSpace(USD_RAW, origin, None, convert=False, linear=True)
    ident, cfg = load_config()
    cs = cfg.getColorSpace(given)
    if cs is None:
        raise ShotError(f"{where}: {origin} names colour space {given!r}, which OCIO config {ident} does "
                        "not have")
    name = cs.getName()
    if cs.isData():  # OCIO's "raw": values as stored, no transform
        return ColourSpace(name, origin, ident, convert=False, linear=True)
    try:
        to_linear = processor(ident, name)
    except ocio.Exception as exc:
        raise ShotError(f"{where}: {origin} {given!r}: OCIO config {ident} cannot convert it to linear "
                        f"Rec.709: {_one_line(exc)}") from None
    if to_linear.isNoOp():
        return ColourSpace(name, origin, ident, convert=False, linear=True)
    srgb = _find(cfg, _SRGB_NAMES)
    if srgb is not None and cfg.getProcessor(name, srgb).isNoOp():
        return ColourSpace(name, origin, ident, convert=False, linear=False)
    processor(ident, name, half_input=True)  # both, before any plate is read
    return ColourSpace(name, origin, ident, convert=True, linear=True)


def plate_space(authored: str | None, first_plate: str, where: str) -> ColourSpace | None:
    """The plates' space: ``skinTracking:platesColorSpace`` (``authored``), else the first
    plate's ``oiio:ColorSpace``; None: each plate by the format rules, as it is read."""
    if authored and authored != AUTO:
        return resolve(authored, "skinTracking:platesColorSpace", where)
    return tag_space(first_plate)


def texture_space(source: str | None, texture: str, shader: str) -> ColourSpace | None:
    """The texture's space: ``inputs:sourceColorSpace`` (``source``) of the ``UsdUVTexture``
    at ``shader``, else the tag of ``texture`` (the first ``<UDIM>`` tile); None: by format."""
    if source and source != AUTO:
        return resolve(source, "inputs:sourceColorSpace", shader)
    if _UDIM.search(texture):
        tiles = sorted(glob.glob(_UDIM.sub("[1-9][0-9][0-9][0-9]", texture)))
        if not tiles:
            return None
        texture = tiles[0]
    return tag_space(texture)


def tag_space(path: str) -> ColourSpace | None:
    """The space the ``oiio:ColorSpace`` tag of ``path`` names, or None when the file has
    none, one of OpenImageIO's plain tags, or one the format rules know by its name
    (``Rec709``, ``g22_rec709``...). A missing or unreadable file is None here: reading it
    fails later with its own message."""
    tag = _file_tag(path)
    if not tag or tag.lower() in _PLAIN_TAGS:
        return None
    _, cfg = load_config()
    if cfg.getColorSpace(tag) is None and tag_linear(tag) is not None:
        return None
    return resolve(tag, "oiio:ColorSpace", path)


def from_linear(pixels: np.ndarray, name: str) -> np.ndarray:
    """Linear Rec.709 ``(H, W, 3)`` pixels in the space ``name`` of the run's config (what a
    camera would have recorded; the generator's log plates)."""
    space = resolve(name, "colour space", "the generator")
    if not space.convert:
        return np.asarray(pixels, np.float32)
    assert space.config is not None
    out = np.ascontiguousarray(pixels, np.float32).copy()
    processor(space.config, space.name, to_linear=False).applyRGB(out)
    return out


def interop_id(name: str) -> str | None:
    """The colour interop ID of the space ``name`` (what ``oiio:ColorSpace`` stores in an EXR:
    OpenImageIO writes only such IDs there), or None."""
    _, cfg = load_config()
    cs = cfg.getColorSpace(name)
    return (cs.getInteropID() or None) if cs is not None else None


def _find(cfg: ocio.Config, names: tuple[str, ...]) -> str | None:
    for n in names:
        cs = cfg.getColorSpace(n)
        if cs is not None:
            return cs.getName()
    return None


def _file_tag(path: str) -> str:
    if not os.path.isfile(path):
        return ""
    inp = oiio.ImageInput.open(path)
    if inp is None:
        oiio.geterror()  # clear it: the read reports the file
        return ""
    try:
        return str(inp.spec().getattribute("oiio:ColorSpace") or "").strip()
    finally:
        inp.close()


def _one_line(exc: Exception) -> str:
    return " ".join(str(exc).split())[:300] or type(exc).__name__
