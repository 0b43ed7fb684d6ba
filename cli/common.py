"""Shared CLI plumbing: exit codes, messages, output naming and atomic writes."""

from __future__ import annotations

import os
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

import click

from reccodec.errors import one_line

EXIT_OK, EXIT_ERROR, EXIT_WARNING = 0, 1, 2
REC_SUFFIX = ".rec"


class Run:
    """Collects the outcome of a multi-file run: errors win over warnings."""

    def __init__(self, quiet: bool = False, verbose: int = 0):
        self.quiet = quiet
        self.verbose = verbose
        self.status = EXIT_OK

    def info(self, msg: str) -> None:
        if not self.quiet:
            click.echo(msg, err=True)

    def detail(self, msg: str) -> None:
        if self.verbose and not self.quiet:
            click.echo(msg, err=True)

    def warn(self, msg: str) -> None:
        click.echo(f"reccodec: warning: {msg}", err=True)
        if self.status == EXIT_OK:
            self.status = EXIT_WARNING

    def error(self, msg: str) -> None:
        click.echo(f"reccodec: {msg}", err=True)
        self.status = EXIT_ERROR

    def exit(self) -> None:
        sys.exit(self.status)

    @property
    def progress(self) -> bool:
        """Progress bars: on a terminal only, and never with -q."""
        return show_progress(self.quiet)


def show_progress(quiet: bool) -> bool:
    return not quiet and sys.stderr.isatty()


def guard(run: Run, label: str, fn, *args) -> None:
    """Run one file's work ``fn(*args)``; report project errors, interrupts, memory and OS
    errors as one line about ``label`` on ``run`` and continue (a closed stdout still ends it)."""
    from reccodec.errors import RecError

    try:
        fn(*args)
    except RecError as exc:
        run.error(f"{label}: {one_line(exc)}" if label not in str(exc) else one_line(exc))
    except KeyboardInterrupt:
        run.error(f"{label}: interrupted")
        raise SystemExit(130)
    except MemoryError:
        run.error(f"{label}: out of memory")
    except BrokenPipeError:
        raise  # a reader such as `head` closed stdout: click exits quietly
    except OSError as exc:
        run.error(f"{label}: {exc.strerror or one_line(exc)}")
    except Exception as exc:  # never a traceback; still one line and a non-zero exit
        run.error(f"{label}: internal error: {type(exc).__name__}: {one_line(exc)}")


def expand_inputs(paths, recursive: bool, want, run: Run) -> list[str]:
    """Expand directories (with -r) into the files ``want(path)`` accepts, sorted."""
    out: list[str] = []
    for p in paths:
        if p != "-" and os.path.isdir(p):
            if not recursive:
                run.error(f"{p}: is a directory (use -r to recurse)")
                continue
            found = sorted(str(f) for f in Path(p).rglob("*") if f.is_file() and want(str(f)))
            if not found:
                run.warn(f"{p}: no matching files")
            out.extend(found)
        else:
            out.append(p)
    return out


def check_target(path: str, force: bool, source: str | None = None) -> None:
    """Refuse an output that exists (without -f), is a directory, lies in a missing directory,
    or is the ``source`` file itself (even with -f: the input would be lost)."""
    from reccodec.errors import RecError

    if source is not None and source != "-" and os.path.exists(path):
        try:
            same = os.path.samefile(path, source)
        except OSError:
            same = False
        if same:
            raise RecError(f"{path}: is the input file; give another output")
    if os.path.isdir(path):
        raise RecError(f"{path}: is a directory")
    if os.path.lexists(path) and not force:
        raise RecError(f"{path}: already exists; use -f to overwrite")
    d = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(d):
        raise RecError(f"{path}: cannot write, directory {d} does not exist")


def atomic_write_bytes(path: str, data: bytes, force: bool) -> None:
    """Write ``data`` to ``path`` via a temp file in the same folder and a rename."""
    from reccodec.formats.registry import umask

    check_target(path, force)
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=d)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~umask())  # mkstemp makes 0600; a .rec gets the usual mode
        os.replace(tmp, path)
    except BaseException:
        with _ignore_oserror():
            os.unlink(tmp)
        raise


@contextmanager
def _ignore_oserror():
    try:
        yield
    except OSError:
        pass


def write_stdout(data: bytes, force: bool) -> None:
    from reccodec.errors import RecError

    out = sys.stdout.buffer  # click.get_binary_stream is deprecated (removed in Click 9)
    if not force and sys.stdout.isatty():
        raise RecError("refusing to write binary data to a terminal (use -f to force, or -o FILE)")
    out.write(data)
    out.flush()


def read_input_bytes(path: str) -> bytes:
    from reccodec.container import open_binary

    if path == "-":
        return sys.stdin.buffer.read()
    with open_binary(path) as f:
        return f.read()


def human(n: int) -> str:
    return f"{n:,}"
