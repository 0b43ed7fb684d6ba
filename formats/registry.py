"""Format registry, suffix lookup, and the read/write entry points (atomic writes)."""

from __future__ import annotations

import os
import tempfile
from typing import Any, Callable

import numpy as np

from reccodec.errors import FormatError

from .cloud import PointCloud

#: Registered formats, keyed by stable name ("bin", "pcd", ...). Values are format objects
#: with ``name``, ``suffixes``, ``options``, ``read(path)`` and ``write(f, cloud, path, **opts)``.
FORMATS: dict[str, Any] = {}
_SUFFIXES: dict[str, str] = {}

#: Field names accepted as intensity (compared case-insensitively), in order of preference.
INTENSITY_NAMES = ("intensity", "scalar_intensity", "reflectance", "i")
#: Field names read as the laser (ring) id, delivered as ``attrs["ring"]``.
RING_NAMES = ("ring", "laser_id", "channel", "laser", "ring_index")


def register_format(name: str, suffixes: tuple[str, ...], options: dict | None = None) -> Callable:
    """Class decorator: register a format under ``name`` for the given suffixes.

    ``options`` maps write option names to their allowed values (or None for any value).
    """

    def deco(cls):
        if name in FORMATS:
            raise ValueError(f"format {name!r} registered twice")
        obj = cls()
        obj.name = name
        obj.suffixes = tuple(s.lower() for s in suffixes)
        obj.options = dict(options or {})
        FORMATS[name] = obj
        for s in obj.suffixes:
            _SUFFIXES[s] = name
        return cls

    return deco


def _supported_suffixes() -> str:
    return ", ".join(sorted(_SUFFIXES))


def format_for_path(path, override: str | None = None) -> str:
    """Format name for ``path``: ``override`` if given, else by suffix (case-insensitive)."""
    path = os.fspath(path)
    if override is not None:
        key = str(override).strip().lower()
        if key in FORMATS:
            return key
        if ("." + key.lstrip(".")) in _SUFFIXES:
            return _SUFFIXES["." + key.lstrip(".")]
        raise FormatError(
            f"{path}: unknown point format {override!r} (supported: {', '.join(sorted(FORMATS))})"
        )
    suffix = os.path.splitext(path)[1].lower()
    if suffix in _SUFFIXES:
        return _SUFFIXES[suffix]
    what = f"suffix {suffix!r}" if suffix else "no suffix"
    raise FormatError(
        f"{path}: unknown point file type ({what}; supported suffixes: {_supported_suffixes()})"
    )


def pick_field(names, candidates=INTENSITY_NAMES) -> str | None:
    """First of ``candidates`` present in ``names`` (case-insensitive); returns the actual name."""
    lower = {}
    for n in names:
        lower.setdefault(n.lower(), n)
    for c in candidates:
        if c in lower:
            return lower[c]
    return None


def header_lines(buf: bytes, pos: int, *, max_lines: int, truncated: str, too_long: str, non_ascii: str,
                 skip: Callable[[list[str]], bool] = lambda parts: False):
    """Yield ``(line, words, end)`` for each non-blank ASCII header line of a text-headed file
    (PCD, PLY) from byte ``pos``; ``end`` is where the next line starts. The caller stops at its
    end-of-header keyword; the three messages name what went wrong otherwise."""
    for _ in range(max_lines):
        nl = buf.find(b"\n", pos)
        if nl < 0:
            raise FormatError(truncated)
        raw, pos = buf[pos:nl], nl + 1
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise FormatError(non_ascii) from None
        parts = line.split()
        if parts and not skip(parts):
            yield line, parts, pos
    raise FormatError(too_long)


def _check_input(path: str) -> None:
    try:
        os.stat(path)
    except FileNotFoundError:
        raise FormatError(f"{path}: no such file") from None
    except OSError as e:
        raise FormatError(f"{path}: cannot open ({e.strerror or e})") from None
    if os.path.isdir(path):
        raise FormatError(f"{path}: is a directory, not a point file")


def read_points(path, format: str | None = None) -> PointCloud:
    """Read a point file; raises FormatError for any unreadable or malformed input."""
    path = os.fspath(path)
    name = format_for_path(path, format)
    _check_input(path)
    spec = FORMATS[name]
    try:
        with np.errstate(over="ignore", invalid="ignore"):  # out-of-range values become inf
            cloud = spec.read(path)
    except FormatError:
        raise
    except MemoryError:
        raise FormatError(f"{path}: out of memory while reading (file too large or corrupt)") from None
    except OSError as e:
        raise FormatError(f"{path}: cannot read ({e.strerror or e})") from None
    except Exception as e:  # any parser failure is a bad file
        raise FormatError(f"{path}: not a valid {name} file ({type(e).__name__}: {e})") from None
    n = cloud.xyz.shape[0]
    if cloud.xyz.shape != (n, 3) or (cloud.intensity is not None and cloud.intensity.shape != (n,)):
        raise FormatError(f"{path}: reader produced inconsistent arrays")
    return cloud


def _validated(path: str, cloud) -> PointCloud:
    try:
        xyz = np.asarray(cloud.xyz)
        inten = cloud.intensity
    except AttributeError:
        raise FormatError(f"{path}: cannot write {type(cloud).__name__}, expected a PointCloud") from None
    if xyz.ndim != 2 or xyz.shape[1] != 3 or xyz.dtype.kind not in "fiu":
        raise FormatError(f"{path}: xyz must be a numeric (N,3) array, got {xyz.dtype} {xyz.shape}")
    if inten is not None:
        inten = np.asarray(inten)
        if inten.shape != (xyz.shape[0],) or inten.dtype.kind not in "fiub":
            raise FormatError(
                f"{path}: intensity must be a numeric ({xyz.shape[0]},) array, got {inten.dtype} {inten.shape}"
            )
    return PointCloud(xyz, inten)


_UMASK: int | None = None


def umask() -> int:
    """The process's file-creation mask (read once; from /proc where it can be read without
    changing it), so written files get the mode a plain ``open`` would give them."""
    global _UMASK
    if _UMASK is None:
        try:
            with open("/proc/self/status") as f:
                for line in f:
                    if line.startswith("Umask:"):
                        _UMASK = int(line.split()[1], 8)
        except (OSError, ValueError):
            pass
        if _UMASK is None:
            _UMASK = os.umask(0o022)
            os.umask(_UMASK)
    return _UMASK


def _write_options(path: str, spec, options: dict) -> dict:
    own = {}
    for key, value in options.items():
        if value is None:
            continue
        if key in spec.options:
            allowed = spec.options[key]
            if allowed is not None and value not in allowed:
                raise FormatError(
                    f"{path}: bad {key}={value!r} (choose from {', '.join(map(str, allowed))})"
                )
            own[key] = value
        elif not any(key in f.options for f in FORMATS.values()):
            known = sorted({k for f in FORMATS.values() for k in f.options})
            raise FormatError(f"{path}: unknown write option {key!r} (known: {', '.join(known)})")
        # options that belong to another format are ignored
    return own


def write_points(path, cloud: PointCloud, format: str | None = None, **options) -> None:
    """Write ``cloud`` atomically (temporary file in the same directory, then ``os.replace``).

    Options meant for other formats are ignored; unknown option names raise FormatError.
    """
    path = os.fspath(path)
    name = format_for_path(path, format)
    spec = FORMATS[name]
    cloud = _validated(path, cloud)
    opts = _write_options(path, spec, options)
    if os.path.isdir(path):
        raise FormatError(f"{path}: is a directory")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise FormatError(f"{path}: cannot write, directory {folder} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=folder)
    except OSError as e:
        raise FormatError(f"{path}: cannot write ({e.strerror or e})") from None
    try:
        with os.fdopen(fd, "wb") as f:
            spec.write(f, cloud, path, **opts)
        os.chmod(tmp, 0o666 & ~umask())
        os.replace(tmp, path)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(e, FormatError) or not isinstance(e, Exception):
            raise
        if isinstance(e, OSError):
            raise FormatError(f"{path}: cannot write ({e.strerror or e})") from None
        raise FormatError(f"{path}: cannot write {name} file ({type(e).__name__}: {e})") from None
