"""LiDAR odometry (KISS-ICP) on raw KITTI scans against the same scans after a codec round trip.

    python benchmarks/bench_odometry.py [--data ../shared/data/kitti] [--sequence 00] [--limit N]
        [--codecs raw,points,range,recnet] [--kitti-correction] [--json out.json]

The scans of one KITTI odometry sequence (``sequences/XX/velodyne/*.bin``) run through
KISS-ICP's own pipeline (``kiss_icp.kiss_icp.KissICP``, default config, scans as stored;
``--kitti-correction`` adds the intrinsic correction KISS-ICP's KITTI loader applies), once as
read and once per codec after compress and decompress. Ground truth is ``poses/XX.txt`` (left-camera poses) moved into the lidar frame
with the calib ``Tr`` (``inv(Tr) @ P @ Tr``), both trajectories starting from the first
frame's pose. Frames are taken in order up to the first gap of more than ``--max-gap`` frame
numbers (a sample of a sequence can skip ahead), then the first ``--limit``.

Per codec: the final position error (m, end of the run), the drift per frame (relative pose
error, translational: mean over consecutive frames of the translation of
``inv(dGT) @ dEst``, m) and the mean bytes per scan (raw: the ``.bin`` file, x y z
reflectance as float32). Codecs: ``raw``, ``points`` (max error 1 cm, the default), ``range``
(its default max error) and ``recnet`` (its default rate), all with intensity.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = ROOT.parent / "shared" / "data" / "kitti"
CODECS = ("raw", "points", "range", "recnet")


# --------------------------------------------------------------------------- codec round trip
def _roundtrip(xyz: np.ndarray, intensity: np.ndarray | None, codec: str) -> tuple[np.ndarray, int]:
    """(decoded N×3 points, compressed bytes) of one scan through ``codec`` with its defaults."""
    import reccodec

    data = reccodec.compress(xyz, codec=codec, sensor="auto", intensity=intensity)
    cloud = reccodec.decompress(data)
    return np.asarray(cloud.xyz, dtype=np.float64), len(data)


# --------------------------------------------------------------------------- KITTI
def _read_calib_tr(path: Path) -> np.ndarray:
    for line in path.read_text().splitlines():
        key, _, vals = line.partition(":")
        if key.strip() in ("Tr", "Tr_velo_to_cam"):
            tr = np.eye(4)
            tr[:3, :4] = np.array(vals.split(), dtype=np.float64).reshape(3, 4)
            return tr
    raise SystemExit(f"{path}: no Tr line")


def _read_poses(path: Path) -> np.ndarray:
    p = np.loadtxt(path, dtype=np.float64).reshape(-1, 3, 4)
    out = np.tile(np.eye(4), (len(p), 1, 1))
    out[:, :3, :] = p
    return out


def _frames(velo: Path, max_gap: int, limit: int | None) -> list[tuple[int, Path]]:
    files = sorted(velo.glob("*.bin"))
    if not files:
        raise SystemExit(f"{velo}: no .bin scans")
    run = [(int(files[0].stem), files[0])]
    for f in files[1:]:
        k = int(f.stem)
        if k - run[-1][0] > max_gap:
            break
        run.append((k, f))
    return run[:limit] if limit else run


# --------------------------------------------------------------------------- odometry and errors
def _odometry(scans: list[np.ndarray], kitti_correction: bool = False) -> np.ndarray:
    """KISS-ICP poses (n, 4, 4) of the scans, the first at the identity."""
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP
    from kiss_icp.pybind import kiss_icp_pybind

    odo = KissICP(load_config(None))
    poses = []
    for pts in scans:
        if kitti_correction:
            pts = np.asarray(kiss_icp_pybind._correct_kitti_scan(kiss_icp_pybind._Vector3dVector(pts)))
        odo.register_frame(pts, np.array([]))
        poses.append(odo.last_pose.copy())
    return np.stack(poses)


def _errors(gt: np.ndarray, est: np.ndarray) -> tuple[float, float]:
    """(final position error m, mean translational RPE per frame m), both starting at frame 0."""
    gt = np.linalg.inv(gt[0]) @ gt
    est = np.linalg.inv(est[0]) @ est
    final = float(np.linalg.norm(gt[-1, :3, 3] - est[-1, :3, 3]))
    if len(gt) < 2:
        return final, 0.0
    dg = np.linalg.inv(gt[:-1]) @ gt[1:]
    de = np.linalg.inv(est[:-1]) @ est[1:]
    rel = np.linalg.inv(dg) @ de
    return final, float(np.linalg.norm(rel[:, :3, 3], axis=1).mean())


# --------------------------------------------------------------------------- main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(DEFAULT_DATA), help="KITTI odometry root (sequences/, poses/)")
    ap.add_argument("--sequence", default="00")
    ap.add_argument("--limit", type=int, default=None, help="use only the first N frames")
    ap.add_argument("--max-gap", type=int, default=5, help="stop at a jump of more frame numbers (default 5)")
    ap.add_argument("--codecs", default=",".join(CODECS), help=f"comma-separated, from {','.join(CODECS)}")
    ap.add_argument("--kitti-correction", action="store_true",
                    help="apply KISS-ICP's KITTI intrinsic scan correction before registering")
    ap.add_argument("--json", default=None, help="write the results here")
    args = ap.parse_args(argv)

    codecs = [c.strip() for c in args.codecs.split(",") if c.strip()]
    bad = [c for c in codecs if c not in CODECS]
    if bad:
        ap.error(f"unknown codec(s) {', '.join(bad)} (choose from {', '.join(CODECS)})")
    root = Path(args.data)
    seq = root / "sequences" / args.sequence
    frames = _frames(seq / "velodyne", args.max_gap, args.limit)
    if len(frames) < 2:
        raise SystemExit(f"{seq}: need at least 2 frames")
    tr = _read_calib_tr(seq / "calib.txt")
    cam = _read_poses(root / "poses" / f"{args.sequence}.txt")
    if frames[-1][0] >= len(cam):
        raise SystemExit(f"{root / 'poses'}: {len(cam)} poses, but frame {frames[-1][0]} exists")
    gt = np.linalg.inv(tr) @ cam[[k for k, _ in frames]] @ tr
    path_m = float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())
    raw = [np.fromfile(f, dtype=np.float32).reshape(-1, 4) for _, f in frames]
    print(f"KITTI {args.sequence}: {len(frames)} frames ({frames[0][0]}..{frames[-1][0]}), "
          f"ground-truth path {path_m:.1f} m", file=sys.stderr)

    results = []
    for codec in codecs:
        t0 = time.perf_counter()
        if codec == "raw":
            scans = [s[:, :3].astype(np.float64) for s in raw]
            sizes = [os.path.getsize(f) for _, f in frames]
        else:
            scans, sizes = [], []
            for s in raw:
                xyz, n = _roundtrip(np.ascontiguousarray(s[:, :3]), np.ascontiguousarray(s[:, 3]), codec)
                scans.append(xyz)
                sizes.append(n)
        t1 = time.perf_counter()
        est = _odometry(scans, args.kitti_correction)
        final, rpe = _errors(gt, est)
        results.append({"codec": codec, "final_error_m": final, "rpe_m": rpe, "bytes_per_scan": float(np.mean(sizes)),
                        "points_per_scan": float(np.mean([len(s) for s in scans])),
                        "codec_s": t1 - t0, "odometry_s": time.perf_counter() - t1})
        print(f"  {codec}: done ({t1 - t0:.1f} s codec, {time.perf_counter() - t1:.1f} s odometry)", file=sys.stderr)

    print(f"{'codec':<8} {'final err m':>11} {'RPE m/frame':>12} {'bytes/scan':>11} {'ratio':>7} {'points/scan':>12}")
    raw_bytes = float(np.mean([os.path.getsize(f) for _, f in frames]))
    for r in results:
        print(f"{r['codec']:<8} {r['final_error_m']:>11.2f} {r['rpe_m']:>12.3f} {r['bytes_per_scan']:>11.0f} "
              f"{raw_bytes / r['bytes_per_scan']:>6.1f}x {r['points_per_scan']:>12.0f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"sequence": args.sequence, "frames": [k for k, _ in frames], "path_m": path_m,
                       "results": results}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
