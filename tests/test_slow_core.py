"""Without the compiled core, the points codec says so once, in one line, and gives the same bytes."""

import subprocess
import sys

import numpy as np

CODE = r"""
import sys, warnings, numpy as np
from reccodec.codecs.points import core, octree, path
core._LIB = path._LIB = octree._LIB = None  # as on a machine where the cores did not build
import reccodec
pts = np.random.default_rng(0).normal(size=(300, 3)).astype(np.float32) * 10
scan = np.fromfile(sys.argv[1], np.float32).reshape(-1, 4)[::30]
with warnings.catch_warnings(record=True) as w:
    warnings.simplefilter("always")
    a = reccodec.compress(pts, codec="points", latent=False)
    b = reccodec.compress(pts, codec="points", latent=False)
    reccodec.decompress(a)
    c = reccodec.compress(scan, codec="points", latent=False, level=1)
    d = reccodec.compress(scan, codec="points", latent=False, level=9)
print(len([x for x in w if issubclass(x.category, core.SlowCoreWarning)]))
print(a.hex(), c.hex(), d.hex())
"""
SCAN = str(__import__("pathlib").Path(__file__).resolve().parents[1] / "fixtures" / "kitti00_000090.bin")


def test_warns_once_and_codes_the_same_bytes():
    from reccodec.codecs.points import core

    assert core.compiled()  # this machine built it: the comparison below needs both
    out = subprocess.run([sys.executable, "-c", CODE, SCAN], capture_output=True, text=True, check=True).stdout.split()
    assert out[0] == "1"
    import reccodec

    pts = np.random.default_rng(0).normal(size=(300, 3)).astype(np.float32) * 10
    scan = np.fromfile(SCAN, np.float32).reshape(-1, 4)[::30]
    assert bytes.fromhex(out[1]) == reccodec.compress(pts, codec="points", latent=False)
    # the whole path (ring lookup, quantization, order, coders, octree) in pure Python: the same bytes
    assert bytes.fromhex(out[2]) == reccodec.compress(scan, codec="points", latent=False, level=1)
    assert bytes.fromhex(out[3]) == reccodec.compress(scan, codec="points", latent=False, level=9)


def test_cli_prints_one_line(tmp_path):
    src = tmp_path / "s.npy"
    np.save(src, np.random.default_rng(1).normal(size=(500, 3)).astype(np.float32) * 10)
    code = ("import sys; from reccodec.codecs.points import core; core._LIB = None; from reccodec.cli import main; "
            f"sys.argv = ['reccodec', 'compress', {str(src)!r}, '--codec', 'points']; main()")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    lines = [x for x in r.stderr.splitlines() if "compiled core" in x]
    assert r.returncode == 0, r.stderr
    assert len(lines) == 1 and lines[0].startswith("reccodec: warning: the points codec's compiled core is not built")
