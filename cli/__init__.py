"""Command-line interface, zstd-style (installed as ``reccodec.cli``).

Heavy imports happen inside each command so ``reccodec --help`` starts fast.
"""

from __future__ import annotations

import click

from reccodec import __version__
from reccodec.runtime import keep_freed_memory

from .commands import compress_cmd, decompress_cmd, info_cmd, test_cmd
from .train_cmd import train_cmd
from .bench_cmd import bench_cmd
from .sim_cmd import sim
from .archive_cmd import list_cmd
from .evalpr_cmd import evalpr_cmd
from .query_cmd import query_cmd
from .serve_cmd import send_cmd, serve_cmd
from .view_cmd import view_cmd


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="reccodec")
@click.pass_context
def main(ctx: click.Context) -> None:
    """reccodec: compress LiDAR scans into small, searchable .rec files."""
    keep_freed_memory()  # codec and search temporaries stay in the heap between calls (reccodec.runtime)
    _one_line_warnings()


def _one_line_warnings() -> None:
    """The library's warnings (a slow pure-Python core, …) as one ``reccodec: warning:`` line each."""
    import warnings

    def show(message, category, filename, lineno, file=None, line=None):
        if category.__module__.startswith("reccodec"):
            click.echo(f"reccodec: warning: {message}", err=True)
        else:
            default(message, category, filename, lineno, file, line)

    default = warnings.showwarning
    if getattr(default, "__name__", "") != "show":
        warnings.showwarning = show


main.add_command(compress_cmd)
main.add_command(decompress_cmd)
main.add_command(info_cmd)
main.add_command(test_cmd)
main.add_command(train_cmd)
main.add_command(bench_cmd)
main.add_command(sim)
main.add_command(list_cmd)
main.add_command(query_cmd)
main.add_command(evalpr_cmd)
main.add_command(serve_cmd)
main.add_command(send_cmd)
main.add_command(view_cmd)
