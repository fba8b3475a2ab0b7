"""Every image read and write goes through OpenImageIO; colour is settled here, once.

Optical flow wants display-encoded grey, like the 8-bit video it was designed on.
EXR (and other float) plates are scene-linear and are encoded with the sRGB transfer
function (values clipped to [0, 1]); 8- and 16-bit formats are display-encoded already
and are used as they are. A file whose ``oiio:ColorSpace`` metadata names a linear space
is treated as linear whatever its format. An image in a space the shot or the file names
(a camera log, ACEScct, ACEScg) is first converted to linear Rec.709 by
:mod:`usdskin.media.colour`.
"""

from __future__ import annotations

import contextlib
import os
from typing import TYPE_CHECKING

import numba
import numpy as np
import OpenImageIO as oiio

from usdskin.errors import MediaError

if TYPE_CHECKING:
    from usdskin.media.colour import ColourSpace

_LINEAR_FORMATS = {"openexr", "hdr", "rla", "softimage"}
_LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)


def tag_linear(tag: str) -> bool | None:
    """Whether an ``oiio:ColorSpace`` tag names a linear (True) or a display-encoded (False)
    space by its name alone, or None when the name says neither."""
    cs = tag.lower()
    if cs:
        # OIIO 3 names an sRGB PNG "srgb_rec709_scene": test the encodings first
        if "srgb" in cs or "gamma" in cs or cs in ("rec709", "g22_rec709", "g18_rec709"):
            return False
        if "linear" in cs or cs.startswith("lin_") or cs in ("acescg", "aces2065-1", "scene_linear"):
            return True
    return None


def _is_linear(fmt: str, spec: oiio.ImageSpec) -> bool:
    named = tag_linear(str(spec.getattribute("oiio:ColorSpace") or ""))
    if named is not None:
        return named
    return fmt in _LINEAR_FORMATS or spec.format.basetype in (oiio.FLOAT, oiio.HALF, oiio.DOUBLE)


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """The sRGB transfer function on values clipped to [0, 1]."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055).astype(np.float32)


def read_image(path: str, what: str = "image") -> tuple[np.ndarray, bool]:
    """Read ``path`` as float32 ``(H, W, C)``; returns ``(pixels, is_scene_linear)``.

    Missing, unreadable, truncated or corrupt files raise :class:`MediaError` naming the file.
    """
    pixels, linear, _ = _read(path, what)
    return _finite(pixels), linear


def read_data(path: str, what: str, count: int) -> np.ndarray:
    """The first ``count`` channels of an image that holds data, not a picture (an STMap):
    float32 ``(H, W, count)`` as stored, framed to the display window like a plate, with
    no colour handling and every NaN kept (data is refused, not repaired)."""
    inp = _open(path, what)
    try:
        spec = inp.spec()
        if spec.nchannels < count:
            raise MediaError(f"{what} has {spec.nchannels} channel(s), {count} needed: {path}")
        _check_memory(spec, list(range(count)), path, what)
        pixels = inp.read_image(0, 0, 0, count, oiio.FLOAT)
        if pixels is None or inp.has_error:
            raise MediaError(f"{what} truncated or corrupt: {path}: {_last_error(inp)}")
    finally:
        inp.close()
    return _frame(np.asarray(pixels, np.float32).reshape(spec.height, spec.width, count), spec)


def data_size(path: str, what: str) -> tuple[int, int]:
    """``(width, height)`` of a data image's frame (its display window), from its header."""
    inp = _open(path, what)
    try:
        spec = inp.spec()
        return int(spec.full_width), int(spec.full_height)
    finally:
        inp.close()


def _finite(pixels: np.ndarray) -> np.ndarray:
    """NaN as 0, +inf as 1, -inf as 0 (a renderer's stray sample must not poison the flow)."""
    if np.all(np.isfinite(pixels)):
        return pixels
    return np.nan_to_num(pixels, nan=0.0, posinf=1.0, neginf=0.0)


def _read(path: str, what: str) -> tuple[np.ndarray, bool, bool]:
    """``(pixels (H, W, C) float32, is_scene_linear, every channel read stored as half)``.

    ``C`` is 3 (the R, G, B channels) or 1 (Y), picked by name (:func:`_picked_channels`);
    ``(H, W)`` is the display window (:func:`_frame`). Always read to float: OpenImageIO's
    Python binding lets go of Python's lock while it reads to float, but not while it reads
    to half (measured: a read-ahead thread reading 1024² half plates to half held the
    tracking thread to 56 % of its pace, to float 93 %)."""
    inp = _open(path, what)
    try:
        spec = inp.spec()
        picked = _picked_channels(spec, path, what)
        _check_memory(spec, picked, path, what)
        lo, hi = min(picked), max(picked) + 1
        formats = spec.channelformats or ()
        half = all((formats[c] if formats else spec.format) == oiio.HALF for c in picked)
        pixels = inp.read_image(0, 0, lo, hi, oiio.FLOAT)
        if pixels is None or inp.has_error:
            raise MediaError(f"{what} truncated or corrupt: {path}: {_last_error(inp)}")
        linear = _is_linear(inp.format_name(), spec)
    finally:
        inp.close()
    pixels = np.asarray(pixels, np.float32).reshape(spec.height, spec.width, hi - lo)
    if picked != list(range(lo, hi)):
        pixels = np.ascontiguousarray(pixels[..., [c - lo for c in picked]])
    return _frame(pixels, spec), linear, half


def _open(path: str, what: str) -> oiio.ImageInput:
    if not os.path.isfile(path):
        raise MediaError(f"{what} not found: {path}")
    inp = oiio.ImageInput.open(path)
    if inp is None:
        raise MediaError(f"{what} unreadable: {path}: {_last_error()}")
    return inp


def _picked_channels(spec: oiio.ImageSpec, path: str, what: str) -> list[int]:
    """Indices of the R, G, B channels, else of Y: the picture, by name, wherever a
    multi-channel EXR stores it (``Z``, ``id`` or ``N.x`` may come first). Names are those
    of the unprefixed layer, case-insensitive (``r``, ``g``, ``b`` as some writers name
    them); an image with neither (alpha only, depth only) is refused."""
    names = [str(n) for n in spec.channelnames]
    index = {n.lower(): i for i, n in reversed(list(enumerate(names)))}
    if all(c in index for c in "rgb"):
        return [index[c] for c in "rgb"]
    if "y" in index:
        return [index["y"]]
    shown = ", ".join(names[:8]) + (", ..." if len(names) > 8 else "")
    raise MediaError(f"{what} has no R, G, B or Y channel (it has {shown}): {path}")


def _check_memory(spec: oiio.ImageSpec, picked: list[int], path: str, what: str) -> None:
    """Refuse an image whose float pixels (the channels ``picked`` and those between them,
    read over the data window, then framed into the display window) need more memory than
    the process can get: a 50000² header in a small file would otherwise be read until
    memory runs out."""
    stored, shown = spec.width * spec.height, spec.full_width * spec.full_height
    framed = (spec.x, spec.y, spec.width, spec.height) != (spec.full_x, spec.full_y, spec.full_width,
                                                            spec.full_height)
    need = 4 * ((max(picked) - min(picked) + 1) * stored + (len(picked) * shown if framed else 0))
    free = available_memory()
    if free is not None and need > free:
        size = f"{spec.full_width}x{spec.full_height} pixels"
        if framed:
            size += f" ({spec.width}x{spec.height} stored)"
        raise MediaError(f"{what} is {size}: reading it needs {need / 2**30:.1f} GiB of memory, "
                         f"{free / 2**30:.1f} GiB is available: {path}")


def available_memory() -> int | None:
    """Bytes this process can still allocate: the system's available memory
    (``MemAvailable``), less under an address-space limit (``ulimit -v``, as farms set);
    None where neither can be read."""
    free: int | None = None
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    free = int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        with contextlib.suppress(ValueError, OSError, AttributeError):
            free = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    try:
        import resource

        limit = resource.getrlimit(resource.RLIMIT_AS)[0]
        if limit != resource.RLIM_INFINITY:
            with open("/proc/self/statm", encoding="ascii") as fh:
                used = int(fh.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
            room = max(limit - used, 0)
            free = room if free is None else min(free, room)
    except (ImportError, OSError, ValueError):
        pass
    return free


def _frame(pixels: np.ndarray, spec: oiio.ImageSpec) -> np.ndarray:
    """The display window of ``pixels`` (the data window's): OpenImageIO's and Nuke's
    convention, that the display window is the frame. Overscan outside it is cropped; what
    an autocropped data window does not cover is black; the plate is the display window's
    size, with its top-left pixel at ``(full_x, full_y)``."""
    x0, y0, w, h = spec.full_x, spec.full_y, spec.full_width, spec.full_height
    if (spec.x, spec.y, spec.width, spec.height) == (x0, y0, w, h):
        return pixels
    out = np.zeros((h, w, pixels.shape[2]), np.float32)
    left, top = max(spec.x, x0), max(spec.y, y0)
    right, bottom = min(spec.x + spec.width, x0 + w), min(spec.y + spec.height, y0 + h)
    if right > left and bottom > top:
        out[top - y0:bottom - y0, left - x0:right - x0] = \
            pixels[top - spec.y:bottom - spec.y, left - spec.x:right - spec.x]
    return out


def image_size(path: str, what: str = "image") -> tuple[int, int]:
    """``(width, height)`` of an image's frame (its display window) from its header alone,
    which also says it has a picture channel and fits in memory (:func:`_read`'s checks)."""
    inp = _open(path, what)
    try:
        spec = inp.spec()
        _check_memory(spec, _picked_channels(spec, path, what), path, what)
        return int(spec.full_width), int(spec.full_height)
    finally:
        inp.close()


def to_display_grey(pixels: np.ndarray, linear: bool) -> np.ndarray:
    """Display-encoded grey ``(H, W)`` float32 in [0, 1] from ``(H, W, C)`` pixels.

    ``srgb_encode`` of each of R, G, B when ``linear``, then Rec. 709 luma, clipped; one
    compiled pass per pixel (every plate goes through it: as numpy temporaries over a
    1024² RGB plate it cost twice the EXR decode itself).
    """
    px = np.ascontiguousarray(pixels, np.float32)
    out = np.empty(px.shape[:2], np.float32)
    _display_grey(px, bool(linear), _LUMA, out)
    return out


@numba.njit(cache=True, nogil=True)
def _encode(x, linear):  # pragma: no cover - compiled
    """One channel of :func:`to_display_grey`, before the luma weight."""
    if linear:
        x = min(max(x, np.float32(0.0)), np.float32(1.0))
        if x <= np.float32(0.0031308):
            x = np.float32(12.92) * x
        else:
            x = np.float32(1.055) * x ** np.float32(1.0 / 2.4) - np.float32(0.055)
    return x


@numba.njit(cache=True, nogil=True)
def _display_grey(pixels, linear, luma, out):  # pragma: no cover - compiled
    """:func:`to_display_grey` per pixel; a one-channel image is grey in all three."""
    h, w, c = pixels.shape
    for i in range(h):
        for j in range(w):
            acc = np.float32(0.0)
            for k in range(3):
                acc += _encode(pixels[i, j, k if c >= 3 else 0], linear) * luma[k]
            out[i, j] = min(max(acc, np.float32(0.0)), np.float32(1.0))


@numba.njit(cache=True, nogil=True, inline="always")
def _half_bits(b):  # pragma: no cover - compiled
    """The half-float bits of the float32 whose bits are ``b`` (uint32), which must be a half
    value exactly, as a half file read to float is: ±inf and subnormals exact, NaN a NaN."""
    sign = (b >> np.uint32(16)) & np.uint32(0x8000)
    exp = np.int64((b >> np.uint32(23)) & np.uint32(0xFF))
    mant = b & np.uint32(0x7FFFFF)
    if exp == 255:  # inf, or NaN (its payload came from the half's own mantissa)
        m = mant >> np.uint32(13)
        if mant != 0 and m == 0:
            m = np.uint32(1)
        return np.uint16(sign | np.uint32(0x7C00) | m)
    if exp < 103:  # zero (a half has nothing smaller than 2^-24)
        return np.uint16(sign)
    if exp > 112:  # a normal half: rebias the exponent 127 -> 15
        return np.uint16(sign | np.uint32((exp - 112) << 10) | (mant >> np.uint32(13)))
    return np.uint16(sign | ((mant | np.uint32(0x800000)) >> np.uint32(126 - exp)))  # subnormal


@numba.njit(cache=True, nogil=True)
def _half_grey(bits, table, luma, out):  # pragma: no cover - compiled
    """:func:`_display_grey` of pixels that are half values (``bits``: the float32 pixels
    viewed as uint32), each channel's encoding looked up by its half bits."""
    h, w, c = bits.shape
    for i in range(h):
        for j in range(w):
            acc = np.float32(0.0)
            for k in range(3):
                acc += table[_half_bits(bits[i, j, k if c >= 3 else 0])] * luma[k]
            out[i, j] = min(max(acc, np.float32(0.0)), np.float32(1.0))


@numba.njit(cache=True, nogil=True)
def _half_rgb(bits, out):  # pragma: no cover - compiled
    """R, G, B half bits ``out (H, W, 3)`` uint16 of ``bits`` (float32 pixels that are half
    values, viewed as uint32); a one-channel image is grey in all three."""
    h, w, c = bits.shape
    for i in range(h):
        for j in range(w):
            for k in range(3):
                out[i, j, k] = _half_bits(bits[i, j, k if c >= 3 else 0])


def half_rgb(pixels: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` float16 of ``(H, W, C)`` float32 pixels whose values are half floats (a
    half file read to float), exactly; compiled, without Python's lock (numpy's cast to
    float16 takes 3x as long and keeps the lock)."""
    bits = np.ascontiguousarray(pixels, np.float32).view(np.uint32)
    out = np.empty((*pixels.shape[:2], 3), np.uint16)
    _half_rgb(bits, out)
    return out.view(np.float16)


@numba.njit(cache=True)
def _encode_all(values, linear, out):  # pragma: no cover - compiled
    for i in range(values.size):
        out[i] = _encode(values[i], linear)


_HALF_TABLES: dict[bool, np.ndarray] = {}


def _half_table(linear: bool) -> np.ndarray:
    """Every half value's channel encoding (65,536 float32), as :func:`read_image` and
    :func:`_display_grey` would give it: NaN as 0, ±inf as 1 and 0."""
    if linear not in _HALF_TABLES:
        values = np.arange(1 << 16, dtype=np.uint32).astype(np.uint16).view(np.float16).astype(np.float32)
        values = _finite(values)
        table = np.empty(values.size, np.float32)
        _encode_all(values, bool(linear), table)
        _HALF_TABLES[linear] = table
    return _HALF_TABLES[linear]


def read_grey(path: str, what: str = "image", space: ColourSpace | None = None) -> np.ndarray:
    """``read_image`` then ``to_display_grey``, bit for bit; ``space``: the image's colour
    space when one was named (:mod:`usdskin.media.colour`; a converting one runs its OCIO
    processor between the two), else the rules above.

    A half-float file (the usual EXR plate) has its channels encoded through a table of all
    65,536 half values, indexed by each pixel's half bits: the per-pixel power was more than
    half of the plate decode's time (docs/speed.md)."""
    pixels, linear, half = _read(path, what)
    if space is not None:
        if space.convert:
            pixels, linear = space.apply(_finite(pixels), half)
            return to_display_grey(_finite(pixels), linear)
        linear = space.linear
    if not half:
        return to_display_grey(_finite(pixels), linear)
    out = np.empty(pixels.shape[:2], np.float32)
    _half_grey(pixels.view(np.uint32), _half_table(linear), _LUMA, out)
    return out


def write_image(path: str, pixels: np.ndarray) -> None:
    """Write float ``(H, W[, C])`` pixels in [0, 1]; 8-bit for PNG/JPEG, half for EXR."""
    arr = np.asarray(pixels, np.float32)
    if arr.ndim == 2:
        arr = arr[..., None]
    h, w, c = arr.shape
    ext = os.path.splitext(path)[1].lower()
    fmt = oiio.HALF if ext == ".exr" else oiio.UINT8
    out = oiio.ImageOutput.create(path)
    if out is None:
        raise MediaError(f"cannot write image {path}: {_last_error()}")
    spec = oiio.ImageSpec(w, h, c, fmt)
    if not out.open(path, spec):
        raise MediaError(f"cannot write image {path}: {out.geterror()}")
    try:
        data = arr if fmt == oiio.HALF else np.clip(np.round(arr * 255.0), 0, 255).astype(np.uint8)
        if not out.write_image(data):
            raise MediaError(f"cannot write image {path}: {out.geterror()}")
    finally:
        out.close()


def _last_error(inp: oiio.ImageInput | None = None) -> str:
    msg = (inp.geterror() if inp is not None else "") or oiio.geterror()
    return " ".join(str(msg).split()) or "unknown error"


def write_channels(path: str, channels: dict[str, np.ndarray], metadata: dict[str, str]) -> None:
    """Write named float32 ``(H, W)`` channels (e.g. ``forward.u``) and string metadata to
    an EXR, through a temporary file renamed into place (a killed writer leaves nothing)."""
    names = list(channels)
    arr = np.ascontiguousarray(np.stack([np.asarray(channels[n], np.float32) for n in names], axis=-1))
    h, w, c = arr.shape
    spec = oiio.ImageSpec(w, h, c, oiio.FLOAT)
    spec.channelnames = tuple(names)
    spec.attribute("compression", "zip")
    for key, value in metadata.items():
        spec.attribute(key, str(value))
    folder, base = os.path.split(path)
    tmp = os.path.join(folder, f".{base}.tmp-{os.getpid()}.exr")
    out = oiio.ImageOutput.create(tmp)
    if out is None:
        raise MediaError(f"cannot write image {path}: {_last_error()}")
    try:
        if not out.open(tmp, spec) or not out.write_image(arr):
            raise MediaError(f"cannot write image {path}: {out.geterror()}")
        out.close()
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def read_channels(path: str, names: tuple[str, ...]) -> tuple[dict[str, np.ndarray], dict[str, str]] | None:
    """The named float32 channels and the string metadata of an image, or None when the
    file is missing, unreadable or lacks a channel (a cache entry to compute again)."""
    inp = oiio.ImageInput.open(path)
    if inp is None:
        oiio.geterror()  # clear it: a missing cache entry is not an error
        return None
    try:
        spec = inp.spec()
        chans = list(spec.channelnames)
        if any(n not in chans for n in names):
            return None
        pixels = inp.read_image(0, 0, 0, spec.nchannels, oiio.FLOAT)
        if pixels is None:
            return None
        meta = {a.name: str(a.value) for a in spec.extra_attribs if isinstance(a.value, str)}
        pixels = np.asarray(pixels, np.float32).reshape(spec.height, spec.width, spec.nchannels)
        return {n: pixels[..., chans.index(n)] for n in names}, meta
    finally:
        inp.close()
