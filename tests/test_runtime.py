"""Process tuning (reccodec.runtime): freed codec temporaries are reused, not faulted in again."""

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from reccodec import api

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc tuning is Linux-only")

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"

# a decoding-only process (as the peer's decoding workers are): page faults per decoded frame
_PROBE = textwrap.dedent("""
    import resource, sys
    if sys.argv[1] == "keep":
        from reccodec.runtime import keep_freed_memory
        assert keep_freed_memory() and keep_freed_memory()
    from reccodec import api
    frames = [open(p, "rb").read() for p in sys.argv[2:]]
    for d in frames:
        api.decompress(d)
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for d in frames * 4:  # scans of different sizes, as a stream of frames has
        api.decompress(d)
    print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / (4 * len(frames)))
""")


def _faults(mode: str, files) -> float:
    out = subprocess.run([sys.executable, "-c", _PROBE, mode, *map(str, files)], capture_output=True, text=True,
                         check=True)
    return float(out.stdout.strip().splitlines()[-1])


def test_decoding_reuses_freed_buffers_instead_of_faulting_them_in(tmp_path):
    files = []
    for p in sorted(FIXTURES.glob("kitti00_*.bin")):
        pts = np.fromfile(p, dtype=np.float32).reshape(-1, 4)[:, :3]
        f = tmp_path / (p.stem + ".rec")
        f.write_bytes(api.compress(pts, codec="range", sensor="kitti-hdl64", latent=False))
        files.append(f)
    plain, keep = _faults("plain", files), _faults("keep", files)
    assert plain > 200  # glibc's defaults hand the decoder's buffers back and fault them in again
    assert keep < plain / 10


@pytest.mark.parametrize("command", ["info", "serve"])
def test_every_command_keeps_freed_memory(command):
    kept = "True"
    probe = (f"import sys\nfrom reccodec.cli import main\nsys.argv = ['reccodec', {command!r}, '--help']\n"
             "try:\n    main()\nexcept SystemExit:\n    pass\nfrom reccodec import runtime\nprint(runtime._done)")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == kept
