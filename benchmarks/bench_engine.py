"""RecNet numpy engine: encoder/decoder time on one core against the direct strided reference.

    python benchmarks/bench_engine.py [SCAN.bin]      (default: fixtures/kitti00_000090.bin)

The engine gathers im2col rows from stride phases and sums transposed-conv taps per output phase;
the reference is the plain strided gather / strided overlap-add. Outputs must be bit-identical;
the script prints both medians and their ratio (same process, same scan).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def ref_conv(x, w, b, stride):
    cout, cin, kh, kw = w.shape
    win = np.lib.stride_tricks.sliding_window_view(x, (kh, kw), axis=(1, 2))[:, :: stride[0], :: stride[1]]
    ho, wo = win.shape[1], win.shape[2]
    cols = np.ascontiguousarray(win.transpose(0, 3, 4, 1, 2)).reshape(cin * kh * kw, ho * wo)
    return (w.reshape(cout, -1) @ cols + b[:, None]).reshape(cout, ho, wo)


def ref_conv_t(x, w, b, stride, out_pad):
    cin, cout, kh, kw = w.shape
    _, h, wd = x.shape
    sh, sw = stride
    ho, wo = (h - 1) * sh + kh + out_pad[0], (wd - 1) * sw + kw + out_pad[1]
    cols = (w.reshape(cin, -1).T @ x.reshape(cin, -1)).reshape(cout, kh, kw, h, wd)
    y = np.zeros((cout, ho, wo), dtype=np.float32)
    for i in range(kh):
        for j in range(kw):
            y[:, i : i + sh * (h - 1) + 1 : sh, j : j + sw * (wd - 1) + 1 : sw] += cols[:, i, j]
    return y + b[:, None, None]


def run_ref(engine, leg, x):
    for op in engine.legs[leg]:
        if op[0] == "conv":
            x = ref_conv(x, op[1], op[2], op[3])
        elif op[0] == "conv_t":
            x = ref_conv_t(x, op[1], op[2], op[3], op[4])
        else:
            x = np.where(x >= 0, x, x * op[1])
    return x


def median_ms(fn, n=21):
    for _ in range(3):
        fn()
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1e3 * float(np.median(ts))


def main(path):
    from threadpoolctl import threadpool_limits

    from reccodec.codecs.recnet.engine import _LOG_RMAX, model_for_sensor
    from reccodec.projection import project
    from reccodec.sensor import get_sensor

    sensor = get_sensor("kitti-hdl64")
    model = model_for_sensor(sensor)
    eng = model.engine
    img = project(np.fromfile(path, np.float32).reshape(-1, 4)[:, :3], sensor).range
    x = (np.log1p(np.clip(img, 0, 120)) / np.float32(_LOG_RMAX)).astype(np.float32)[None]
    with threadpool_limits(limits=1, user_api="blas"):
        z = eng._run("encoder", x)
        same_enc = np.array_equal(z, run_ref(eng, "encoder", x))
        same_dec = np.array_equal(eng._run("decoder", z), run_ref(eng, "decoder", z))
        e_new, e_ref = median_ms(lambda: eng._run("encoder", x)), median_ms(lambda: run_ref(eng, "encoder", x))
        d_new, d_ref = median_ms(lambda: eng._run("decoder", z)), median_ms(lambda: run_ref(eng, "decoder", z))
    print(f"model {model.id}  scan {Path(path).name}  bit-identical: encoder {same_enc}, decoder {same_dec}")
    print(f"encoder  {e_new:7.2f} ms   reference {e_ref:7.2f} ms   speed-up {e_ref / e_new:.2f}x   target <= 10 ms")
    print(f"decoder  {d_new:7.2f} ms   reference {d_ref:7.2f} ms   speed-up {d_ref / d_new:.2f}x   target <= 10 ms")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else str(ROOT / "fixtures" / "kitti00_000090.bin"))
