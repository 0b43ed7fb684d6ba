"""Reconstruction quality of a RecNet training checkpoint on held-out scans, before any export.

    python benchmarks/eval_checkpoint.py CKPT.pt DIR [DIR...]

Each DIR holds KITTI-layout ``.bin`` scans. Every scan is projected into the checkpoint's sensor
grid, encoded and decoded with the float latent (no quantization, no prior) and unprojected
where the validity logit is above 0, then compared with the *original* cloud: Corr@0.5 m both
ways, Chamfer distance and D1 PSNR (means over scans). Corr orig→rec is also split by the range
of the original points (0–10, 10–20, 20–40, 40+ m), next to the same split for a lossless
projection into the grid, which bounds what any reconstruction in that grid can reach.
"""

import argparse
import glob
import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from reccodec.eval.metrics import chamfer, correspondence, d1_psnr  # noqa: E402
from reccodec.learn.model import build_model, normalize_range  # noqa: E402
from reccodec.learn.train import decode_range  # noqa: E402
from reccodec.projection import project, unproject  # noqa: E402
from reccodec.sensor import get_sensor  # noqa: E402

BANDS = (0.0, 10.0, 20.0, 40.0, np.inf)


def load(path: str):
    ck = torch.load(path, map_location="cpu", weights_only=False)
    net = build_model(ck["variant"])
    net.load_state_dict(ck["model"])
    return net.eval(), get_sensor(ck["sensor"]), ck


def reconstruct(net, sensor, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(reconstructed points, points of the lossless projection)."""
    img = project(xyz, sensor).range
    with torch.no_grad():
        rec = decode_range(net, net.encode(normalize_range(torch.from_numpy(img)[None, None])))[0]
    return unproject(rec.numpy().astype(np.float32), sensor), unproject(img, sensor)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("dirs", nargs="+")
    args = ap.parse_args()
    torch.set_num_threads(1)
    net, sensor, ck = load(args.checkpoint)
    print(f"{args.checkpoint}: variant {ck['variant']}, sensor {sensor.name}, step {ck['step']}, "
          f"range loss {ck.get('range_loss', 'mse')}")
    nb = len(BANDS) - 1
    for d in args.dirs:
        files = sorted(glob.glob(os.path.join(d, "*.bin")))
        m = {"o2r": [], "r2o": [], "chamfer": [], "d1": []}
        hit, hit_l, tot = np.zeros(nb), np.zeros(nb), np.zeros(nb)
        for f in files:
            xyz = np.fromfile(f, np.float32).reshape(-1, 4)[:, :3]
            rec, lossless = reconstruct(net, sensor, xyz)
            m["o2r"].append(correspondence(xyz, rec))
            m["r2o"].append(correspondence(rec, xyz))
            m["chamfer"].append(chamfer(xyz, rec))
            m["d1"].append(d1_psnr(xyz, rec))
            band = np.digitize(np.linalg.norm(xyz, axis=1), BANDS) - 1
            near = cKDTree(rec).query(xyz)[0] <= 0.5
            near_l = cKDTree(lossless).query(xyz)[0] <= 0.5
            for k in range(nb):
                sel = band == k
                tot[k] += sel.sum()
                hit[k] += (sel & near).sum()
                hit_l[k] += (sel & near_l).sum()
        if not files:
            print(f"{d}: no .bin scans")
            continue
        share = tot / max(tot.sum(), 1)
        with np.errstate(invalid="ignore"):
            band_corr, band_l = hit / tot, hit_l / tot
        print(f"{d}: {len(files)} scans, Corr@0.5 orig→rec {np.mean(m['o2r']):.3f}, rec→orig {np.mean(m['r2o']):.3f}, "
              f"Chamfer {np.mean(m['chamfer']):.3f} m, D1 {np.mean(m['d1']):.1f} dB")
        labels = ("0-10", "10-20", "20-40", "40+")
        print("  range band (m)     " + "  ".join(f"{s:>6}" for s in labels))
        print("  share of points    " + "  ".join(f"{v:6.3f}" for v in share))
        print("  Corr orig→rec      " + "  ".join(f"{v:6.3f}" for v in band_corr))
        print("  lossless grid      " + "  ".join(f"{v:6.3f}" for v in band_l))


if __name__ == "__main__":
    main()
