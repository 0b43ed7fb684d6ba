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
