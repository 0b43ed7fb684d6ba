"""The project's own exception types. Only these may escape the library's readers."""


class RecError(Exception):
    """Base class for every error reccodec reports to a user (one clear line, no traceback)."""


class FormatError(RecError):
    """A point file could not be read or written (unknown suffix, wrong layout, bad header)."""


class ContainerError(RecError):
    """A `.rec` file is malformed: bad magic, truncated, reserved bits set, bad checksum."""


class ChecksumError(ContainerError):
    """The stored checksum does not match the bytes read."""


class VersionError(ContainerError):
    """The file uses a major version this reader does not know."""


class CodecError(RecError):
    """Unknown codec id, bad codec parameters, or a payload the codec cannot decode."""


class SensorError(RecError):
    """Unknown sensor preset or an impossible sensor description."""


class InputError(RecError):
    """Bad point data (for example every point is NaN)."""


def one_line(exc: BaseException, *, typed: bool = False, joined: bool = False, limit: int | None = None) -> str:
    """``exc`` as one line of text for a user: the first line of its message, or with ``joined``
    the whole message with every run of whitespace (line breaks included) made one space;
    prefixed by the exception's type name with ``typed``; cut to ``limit`` characters (and an
    ellipsis) when given. An empty message gives the type name."""
    if joined:
        text = " ".join(str(exc).split())
        lines = [text] if text else []
    else:
        lines = str(exc).strip().splitlines()
    if not lines:
        return type(exc).__name__
    line = f"{type(exc).__name__}: {lines[0]}" if typed else lines[0]
    return line[:limit] + "…" if limit is not None and len(line) > limit else line
