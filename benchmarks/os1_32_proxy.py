"""Real OS1-32-like scans from KITTI HDL-64E scans, for measuring the 32-row model on real data.

    python benchmarks/os1_32_proxy.py --out DIR FRAME.bin...

No real OS1-32 scan ships with the repository. This keeps, for each of the OS1-32's 32 uniform
beams (+16.6..-16.6 deg), the KITTI laser nearest in elevation when it lies within a quarter of
the OS1-32 beam spacing, and every second return of that laser in firing order (an HDL-64E ring
has ~2,000 returns a turn, an OS1-32 1,024). KITTI has no laser above +2 deg, so the upper 13
beams stay empty; the rest of the scan is a real street seen by real lasers. The output files
are KITTI-layout .bin files (x, y, z, reflectance).
"""

import argparse
from pathlib import Path

import numpy as np

from reccodec.sensor import get_sensor
from reccodec.sensor.fit import fit_lasers


def proxy(a: np.ndarray) -> np.ndarray:
    fit = fit_lasers(a[:, :3])
    el = np.asarray(fit.table.elevations)
    beams = np.asarray(get_sensor("os1-32").lasers.elevations)
    spacing = abs(beams[0] - beams[1])
    keep = np.zeros(len(a), bool)
    for b in beams:
        k = int(np.argmin(np.abs(el - b)))
        if abs(el[k] - b) > spacing / 4:
            continue
        idx = np.flatnonzero(fit.row == k)
        keep[idx[::2]] = True
    return a[keep]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("files", nargs="+")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for f in args.files:
        a = np.fromfile(f, np.float32).reshape(-1, 4)
        p = proxy(a)
        p.astype("<f4").tofile(out / Path(f).name)
        print(f"{Path(f).name}: {len(a)} -> {len(p)} points")


if __name__ == "__main__":
    main()
