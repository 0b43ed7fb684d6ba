"""Benchmark ``--sensor auto``: what the laser fit finds, and how long it takes.

    python benchmarks/bench_sensor_fit.py [--kitti DIR] [--repeat 5] [--no-sim] [--timings-only]
        [--sim-root DIR] [--bytes]

Cases, each printed with the rings found, the lasers' elevation span, the azimuth steps per
turn, the share of points assigned to a ring, the sensor chosen (a preset when the data agrees
with its table, else ``auto`` with a row per laser) and the fit time:

- the real KITTI scans in ``--kitti`` (default: the shared KITTI 00 drive), in their file order
  (firing order), shuffled (clustering), and with 0.3 % stray points at +4..+6 deg;
- the once-per-stream check (``ring_share``: a later frame's far points on the stream's rings)
  of the first scan against its own sensor;
- simulated scans (``reccodec.sim``) of every preset, a non-uniform 128-beam sensor over
  -25..+15 deg and a 32-beam sensor tilted by 2/-4 deg (roll/pitch), in firing order, shuffled,
  and with the simulator's ring ids as a ``ring`` field.

Times are single-threaded; the fit time is the median of --repeat runs, with the time of
projecting the same scan to the kitti-hdl64 range image (eq. 1) in the same process beside it,
since a shared machine inflates wall-clock times.

The timing table (first) gives the minimum of --repeat runs of ``estimate_sensor`` and
``estimate_table`` (wall clock, and process CPU time, which a busy machine inflates less) on the
first KITTI scan and on frame 1 of simulated vlp16, hdl32, os1-64, os1-128 and livox-avia
drives (``reccodec sim --scans 2 --seed 1 --sensor NAME``, written under --sim-root unless
there already) and of a drive of the non-uniform 128-beam sensor (no preset's table: the
firing-order fit of every point, and the elevation histogram when shuffled), each in file
order, shuffled and tilted by 10/-7 deg (roll/pitch); with --bytes also the ``points`` codec's
bytes for the fitted sensor.
"""

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import glob  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from reccodec.projection import project  # noqa: E402
from reccodec.sensor import estimate_sensor, fit_lasers, get_sensor, ring_share, tilt_matrix  # noqa: E402

KITTI = "/work/shared/data/kitti/sequences/00/velodyne"
NONUNIFORM_128 = tuple(np.round(np.r_[np.linspace(15, 5, 10, endpoint=False), np.linspace(5, -6, 80, endpoint=False),
                                      np.linspace(-6, -25, 38)], 4).tolist())


def strays(n, rng):
    az, el, r = rng.uniform(-np.pi, np.pi, n), np.radians(rng.uniform(4, 6, n)), rng.uniform(5, 50, n)
    return np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1).astype(np.float32)


def median_ms(fn, repeat):
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def row(case, fit, sensor, ms=None):
    t = fit.table
    tilt = f"{t.tilt[0]:+.1f}/{t.tilt[1]:+.1f}" if t.tilt is not None else "-"
    rows = " (row/laser)" if sensor.laser_rows else ""
    tm = f"{ms:7.1f}" if ms is not None else " " * 7
    print(f"{case:<34} {fit.method:<16} {fit.rings:>5} {t.elevations[0]:+7.2f}..{t.elevations[-1]:+7.2f} "
          f"{t.columns:>6} {100 * fit.share:6.1f}% {tilt:>11}  {tm}  {sensor.name}{rows}")


def header():
    print(f"{'case':<34} {'method':<16} {'rings':>5} {'lasers (deg)':>17} {'steps':>6} {'on ring':>7} "
          f"{'tilt':>11}  {'fit ms':>7}  sensor")


def kitti_cases(directory, repeat):
    files = sorted(glob.glob(os.path.join(directory, "*.bin")))
    if not files:
        print(f"(no KITTI scans in {directory})")
        return
    rng = np.random.default_rng(0)
    summary = {k: [] for k in ("order", "shuffled", "strays")}
    names = {k: {} for k in summary}
    for i, f in enumerate(files):
        p = np.fromfile(f, dtype="<f4").reshape(-1, 4)[:, :3]
        variants = {"order": p, "shuffled": p[rng.permutation(len(p))],
                    "strays": np.concatenate([p, strays(int(0.003 * len(p)), rng)])}
        for k, q in variants.items():
            fit = fit_lasers(q)
            s = estimate_sensor(q)
            summary[k].append((fit.rings, fit.share))
            names[k][s.name] = names[k].get(s.name, 0) + 1
            if i == 0:
                ms = median_ms(lambda: estimate_sensor(q), repeat)
                row(f"KITTI {os.path.basename(f)} {k}", fit, s, ms)
                proj = median_ms(lambda: project(q, get_sensor("kitti-hdl64")), repeat)
                print(f"{'':<34} ({len(q):,} points; eq. (1) projection of the same scan: {proj:.1f} ms, "
                      f"fit/projection {ms / proj:.2f}x)")
                if k == "order":
                    chk = median_ms(lambda: ring_share(s, q), 5 * repeat)
                    print(f"{'':<34} (the once-per-stream check of a later frame: {chk:.2f} ms, "
                          f"check/projection {chk / proj:.2f}x)")
    print()
    for k in summary:
        r = np.array(summary[k])
        rings, counts = np.unique(r[:, 0].astype(int), return_counts=True)
        print(f"KITTI x{len(files)} {k:<9} rings {dict(zip(rings.tolist(), counts.tolist()))}, on ring "
              f"min {100 * r[:, 1].min():.1f}% median {100 * np.median(r[:, 1]):.1f}%, sensor {names[k]}")


def sim_cases(repeat):
    from reccodec import sim

    scene = sim.build_scene(0)
    traj = sim.plan_trajectory(scene.layout, 3, 0)
    models = {n: sim.beam_model(n) for n in ("kitti-hdl64", "hdl32", "vlp16", "os1-32", "os1-64", "os1-128")}
    models["non-uniform 128"] = sim.BeamModel("nu128", NONUNIFORM_128, 1800, max_range=120.0)
    models["tilted hdl32 (2/-4)"] = models["hdl32"]
    rng = np.random.default_rng(0)
    for name, bm in models.items():
        s = sim.Simulator(scene, bm, nthreads=1)
        # ring ids of the simulator's rays, in its output order (ring after ring)
        pts = s.scan(traj.poses[1], np.random.default_rng(1), traj.poses[0], traj.poses[2])[:, :3]
        if name.startswith("tilted"):
            pts = pts @ tilt_matrix((2.0, -4.0)).astype(np.float32)
        # the file's ring field: every point's nearest laser of the firing-order fit (a driver
        # numbers every return), beyond the fan the outer laser on that side
        table = fit_lasers(pts).table
        ring = table.assign(pts).row
        up = np.degrees(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1]))) > table.elevations[0]
        ring = np.where(ring >= 0, ring, np.where(up, 0, len(table) - 1))
        perm = rng.permutation(len(pts))
        for variant, q, rf in (("order", pts, None), ("shuffled", pts[perm], None),
                               ("ring field, shuffled", pts[perm], ring[perm])):
            fit = fit_lasers(q, ring=rf)
            sen = estimate_sensor(q, ring=rf)
            ms = median_ms(lambda: estimate_sensor(q, ring=rf), max(1, repeat // 2))
            row(f"sim {name} {variant}", fit, sen, ms)


TIMING_SIMS = ("vlp16", "hdl32", "os1-64", "os1-128", "livox-avia")


def _sim_frame(root, name, model=None):
    from reccodec import sim

    d = os.path.join(root, name)
    f = os.path.join(d, "sequences", "00", "velodyne", "000001.bin")
    if not os.path.exists(f):
        sim.write_sequence(d, 2, seed=1, sensor=model or name, nthreads=1, force=True)
    return np.fromfile(f, dtype="<f4").reshape(-1, 4)


def min_ms(fn, repeat):
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return 1e3 * min(wall), 1e3 * min(cpu)


def timing_cases(kitti_dir, sim_root, repeat, with_bytes):
    from reccodec.sensor import estimate_table

    files = sorted(glob.glob(os.path.join(kitti_dir, "*.bin")))
    scans = {}
    if files:
        scans["KITTI 000000"] = np.fromfile(files[0], dtype="<f4").reshape(-1, 4)
    for name in TIMING_SIMS:
        scans[f"sim {name}"] = _sim_frame(sim_root, name)
    from reccodec import sim

    scans["sim non-uniform 128"] = _sim_frame(sim_root, "nu128", sim.BeamModel("nu128", NONUNIFORM_128, 1800, max_range=120.0))
    rng = np.random.default_rng(0)
    R = tilt_matrix((10.0, -7.0))
    print(f"{'scan':<22} {'variant':<9} {'points':>8} {'sensor ms':>10} {'(cpu)':>6} {'table ms':>9} {'(cpu)':>6}  "
          f"{'fit':<40}" + ("  points bytes" if with_bytes else ""))
    for case, q in scans.items():
        tilted = q.copy()
        tilted[:, :3] = (q[:, :3].astype(np.float64) @ R.T).astype(np.float32)
        for variant, c in (("order", q), ("shuffled", q[rng.permutation(len(q))]), ("tilted", tilted)):
            xyz = c[:, :3]
            sw, sc = min_ms(lambda: estimate_sensor(xyz), repeat)
            tw, tc = min_ms(lambda: estimate_table(xyz), repeat)
            s = estimate_sensor(xyz)
            t = s.lasers
            what = s.name + (f" {len(t)} lasers" if t is not None else " no lasers")
            if t is not None and t.tilt is not None:
                what += f" tilt {t.tilt[0]:+.2f}/{t.tilt[1]:+.2f}"
            line = f"{case:<22} {variant:<9} {len(c):>8,} {sw:>10.1f} {sc:>6.1f} {tw:>9.1f} {tc:>6.1f}  {what:<40}"
            if with_bytes:
                import reccodec

                line += f"  {len(reccodec.compress(c, codec='points', latent=False)):>12,}"
            print(line, flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--kitti", default=KITTI)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--no-sim", action="store_true")
    ap.add_argument("--timings-only", action="store_true", help="only the timing table")
    ap.add_argument("--sim-root", default="/tmp/reccodec_bench_sensor_fit", help="where the simulated drives are")
    ap.add_argument("--bytes", action="store_true", help="the points codec's bytes in the timing table")
    a = ap.parse_args()
    timing_cases(a.kitti, a.sim_root, a.repeat, a.bytes)
    if a.timings_only:
        return
    print()
    header()
    kitti_cases(a.kitti, a.repeat)
    if not a.no_sim:
        print()
        header()
        sim_cases(a.repeat)


if __name__ == "__main__":
    main()
