"""RecNet codec figures on held-out real scans: quality, payload size, encode/decode ms, startup.

    python benchmarks/bench_recnet.py [SCANS...]      (default: fixtures/kitti00_000090.bin, _000199.bin)

Quality is measured against the original cloud and against the 64×900 projected cloud
(the best any range-image codec at this resolution can do). Timings are single-threaded
medians after warm-up; startup is a full `reccodec compress` process, timed against
`python -c pass` in the same run.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def median_ms(fn, n=15):
    for _ in range(3):
        fn()
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1e3 * float(np.median(ts))


def _label(bits) -> str:
    return "prior r3" if bits == "prior" else f"{bits:2d}-bit"


def main(paths):
    import torch

    torch.set_num_threads(1)
    from reccodec import api
    from reccodec.codecs.recnet.engine import model_for_sensor
    from reccodec.eval.metrics import evaluate
    from reccodec.projection import project, unproject
    from reccodec.sensor import get_sensor

    sensor = get_sensor("kitti-hdl64")
    model = model_for_sensor(sensor)
    print(f"model {model.id} sha256 {model.sha256[:12]}  ({model.path.stat().st_size / 1e6:.2f} MB float16)")
    rows = []
    for p in paths:
        pts = np.fromfile(p, np.float32).reshape(-1, 4)[:, :3]
        proj = unproject(project(pts, sensor).range, sensor)
        for bits in (16, 8, "prior"):  # "prior": the default file (latent prior, rate 3)
            opts = {} if bits == "prior" else {"latent_bits": bits}
            data = api.compress(pts, codec="recnet", sensor=sensor, **opts)
            dec = api.decompress(data).xyz
            m_orig = evaluate(pts, dec)
            m_proj = evaluate(proj, dec)
            rows.append((Path(p).name, bits, data, m_orig, m_proj))
            print(
                f"{Path(p).name} {_label(bits)}: file {len(data):6d} B  "
                f"vs original: Corr@0.5 {m_orig['corr_ref_to_test']:.3f}/{m_orig['corr_test_to_ref']:.3f} "
                f"Geom {m_orig['geom_sim']:.3f} Norm {m_orig['norm_sim']:.3f} Curv {m_orig['curv_sim']:.3f} "
                f"Chamfer {m_orig['chamfer']:.3f} D1 {m_orig['d1_psnr']:.1f} dB | "
                f"vs projected: Corr {m_proj['corr_ref_to_test']:.3f}/{m_proj['corr_test_to_ref']:.3f} "
                f"Geom {m_proj['geom_sim']:.3f} Chamfer {m_proj['chamfer']:.3f}"
            )
    img = project(np.fromfile(paths[0], np.float32).reshape(-1, 4)[:, :3], sensor).range
    lat = model.encode(img)
    t_proj = median_ms(lambda: project(np.fromfile(paths[0], np.float32).reshape(-1, 4), sensor))
    t_enc = median_ms(lambda: model.encode(img))
    t_dec = median_ms(lambda: model.decode(lat))
    t_unproj = median_ms(lambda: unproject(img, sensor))
    print(f"\nsingle thread, median: projection {t_proj:.2f} ms, encoder {t_enc:.2f} ms, decoder {t_dec:.2f} ms, "
          f"inverse projection {t_unproj:.2f} ms")
    for bits in (16, 8, "prior"):
        sel = [r for r in rows if r[1] == bits]
        print(f"mean over {len(sel)} scans, {_label(bits)}: file {np.mean([len(r[2]) for r in sel]):.0f} B, "
              f"Corr@0.5 (orig→rec) {np.mean([r[3]['corr_ref_to_test'] for r in sel]):.3f}, "
              f"(rec→orig) {np.mean([r[3]['corr_test_to_ref'] for r in sel]):.3f}, "
              f"GeomSim {np.mean([r[3]['geom_sim'] for r in sel]):.3f}, "
              f"vs projected Corr {np.mean([r[4]['corr_ref_to_test'] for r in sel]):.3f}/"
              f"{np.mean([r[4]['corr_test_to_ref'] for r in sel]):.3f} "
              f"Geom {np.mean([r[4]['geom_sim'] for r in sel]):.3f}")
    # startup: a whole process, against a bare interpreter
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "x.rec")

        def run(cmd):
            t = time.perf_counter()
            subprocess.run(cmd, check=True, capture_output=True)
            return time.perf_counter() - t

        bare = min(run([sys.executable, "-c", "pass"]) for _ in range(3))
        imp = min(run([sys.executable, "-c", "import reccodec.cli"]) for _ in range(3))
        full = min(run([sys.executable, "-m", "reccodec", "compress", paths[0], "-o", out, "-f", "-q",
                        "--codec", "recnet"]) for _ in range(3))
        rng = min(run([sys.executable, "-m", "reccodec", "compress", paths[0], "-o", out, "-f", "-q",
                       "--codec", "range", "--no-latent"]) for _ in range(3))
    print(f"startup: bare python {bare * 1e3:.0f} ms, import reccodec.cli {imp * 1e3:.0f} ms, "
          f"`compress --codec recnet` end to end {full * 1e3:.0f} ms, `compress --codec range --no-latent` {rng * 1e3:.0f} ms")


if __name__ == "__main__":
    args = sys.argv[1:] or [str(ROOT / "fixtures" / "kitti00_000090.bin"), str(ROOT / "fixtures" / "kitti00_000199.bin")]
    main(args)
