"""Real-time figures of the ``points`` codec against Cloudini, Draco and zstd, per sensor.

    python benchmarks/bench_realtime.py [--limit N] [--repeat 5] [--sensors kitti,fixtures,vlp16,hdl32,os1-64,os1-128]
                                        [--data DIR] [--seed S] [--no-stages] [--no-archive] [--threads N]
                                        [--json OUT]

Sources: ``kitti`` (the real KITTI 00 scans under ../shared/data, float32 x, y, z, reflectance),
``fixtures`` (the three KITTI scans in fixtures/) and simulated scans of other sensors
(``reccodec sim --sensor S``, written into a temporary folder at run time). ``--limit N`` scans
per source (default: 10 real, 2 simulated).

Codecs, in one process, one thread (BLAS, OpenMP and torch pinned to one), every point within
e = 1 cm (Euclidean) where lossy:

- ``points`` through the library, ``reccodec.compress(a, codec="points", max_error=0.01,
  latent=False)``, with ``sensor="auto"`` (the laser table fitted per file) and with the fitted
  :class:`~reccodec.sensor.Sensor` passed in, as a stream that fitted it once would;
  decode is ``reccodec.decompress``;
- Cloudini (``pureini``, lossy, zstd stage): resolution 2e/√3 on x, y and z, so that its
  Euclidean error stays within e, and 0.001 on intensity;
- Draco (``DracoPy``, level 7) at the smallest quantization whose measured max error, both
  ways, is <= e (benchmarks/bench_points.py's match), its intensity anchor zstd-19 beside it;
- zstd-3 and zstd-19 of the raw float32 bytes (lossless).

Per codec: bytes (and their ratio to Cloudini's), encode and decode ms (per scan the minimum
thread-CPU time of ``--repeat`` runs, the codecs' runs interleaved round by round so that load
elsewhere on the machine falls on all of them alike, then the median over scans), MB/s of raw cloud
(16 B a point) in and out, scans/s and the multiple of a 10 Hz sensor's rate, and the peak of
Python's traced allocations (tracemalloc: numpy buffers and Python objects, not a C/C++/Rust
library's own heap) while encoding and decoding, as a multiple of the raw cloud's bytes.
Every decode is checked against the bound once, outside the timings.

Then one file with ``-T 1`` against ``-T N`` (``--threads``, default 2 on a machine of 2 cores or
more): wall ms of ``reccodec.compress`` with the descriptors on and of ``reccodec.decompress`` per
level, the bytes checked equal. Then where the ``points`` encode spends its time (the library's functions wrapped from
outside for the measurement, nothing changed in them): the sensor fit, the laser table, the
payload's stages, the descriptors (``latent=True``) and the frame. Then the archive path:
``reccodec compress -r DIR -o X.rec --codec points -T 1`` against one Python process that reads
the same files and Cloudini-encodes them into one file: whole processes (wall, and the marginal
(t_N − t_1)/(N − 1) from 3 scans), then the same in this process through
``reccodec.batch.create_archive`` (thread-CPU per scan, with and without the descriptors).

Optional packages missing (``pureini``, ``DracoPy``): one line naming ``pip install ".[bench]"``.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from contextlib import contextmanager  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
KITTI = ROOT.parent / "shared" / "data" / "kitti" / "sequences" / "00" / "velodyne"
FIXTURES = ROOT / "fixtures"
SIMULATED = ("vlp16", "hdl32", "os1-64", "os1-128")
SOURCES = ("kitti", "fixtures") + SIMULATED
E = 0.01  # the bound, metres
CLOUDINI_XYZ = 2 * E / math.sqrt(3)  # per-axis step whose worst-case Euclidean error is e
CLOUDINI_INTENSITY = 0.001
DRACO_BITS = range(9, 21)
SENSOR_HZ = 10.0
INSTALL = 'pip install ".[bench]"'


def need(module: str, what: str):
    """The module, or exit with one line naming the extra that installs it."""
    try:
        return importlib.import_module(module)
    except ImportError:
        sys.exit(f"bench_realtime: {what} needs the Python package '{module}' ({INSTALL})")


def optional(module: str, what: str):
    try:
        return importlib.import_module(module)
    except ImportError:
        print(f"bench_realtime: '{module}' missing, {what} rows skipped ({INSTALL})", file=sys.stderr)
        return None


# --------------------------------------------------------------------------- the machine


def machine() -> str:
    model = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    cores = os.cpu_count() or 1
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = cores
    from reccodec.codecs.points import core

    return (f"{model}, {cores} cores ({usable} usable); Python {platform.python_version()}, numpy {np.__version__}; "
            f"points core compiled: {core.compiled()}")


# --------------------------------------------------------------------------- timing


def timed(fn, repeat: int):
    """(result, min thread-CPU ms, min wall ms) of ``repeat`` runs after one warm-up."""
    return interleaved({"_": fn}, repeat)["_"]


def interleaved(fns: dict, repeat: int) -> dict:
    """name -> (result, min thread-CPU ms, min wall ms): one warm-up each, then ``repeat`` rounds
    that run every function once in turn, so that a burst of load elsewhere on the machine
    falls on all of them alike."""
    out = {k: fn() for k, fn in fns.items()}
    cpu = dict.fromkeys(fns, float("inf"))
    wall = dict.fromkeys(fns, float("inf"))
    for _ in range(repeat):
        for k, fn in fns.items():
            w, t = time.perf_counter(), time.thread_time()
            out[k] = fn()
            cpu[k] = min(cpu[k], time.thread_time() - t)
            wall[k] = min(wall[k], time.perf_counter() - w)
    return {k: (out[k], 1e3 * cpu[k], 1e3 * wall[k]) for k in fns}


def peak_alloc(fn) -> int:
    """Peak bytes Python's allocators (numpy's buffers included) hold above the start while ``fn`` runs."""
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        base = tracemalloc.get_traced_memory()[0]
        fn()
        return tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()


def max_error(a: np.ndarray, b: np.ndarray) -> float:
    """Max nearest-neighbour distance, both ways (the codecs reorder points)."""
    from scipy.spatial import cKDTree

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if len(a) == 0 or len(b) == 0:
        return 0.0 if len(a) == len(b) else float("inf")
    return float(max(cKDTree(b).query(a)[0].max(), cKDTree(a).query(b)[0].max()))


# --------------------------------------------------------------------------- codecs


class Codec:
    """One contender: ``encode(a) -> bytes`` and ``decode(bytes) -> (xyz, intensity)``."""

    name = ""
    lossless = False

    def prepare(self, a: np.ndarray) -> None:
        """Per-scan setup outside the timings (a fitted sensor, a matched quantization)."""

    def note(self) -> str:
        return ""

    def reset(self) -> None:
        """Forget the notes of the last source."""
        for k in ("fitted", "used"):
            if hasattr(self, k):
                setattr(self, k, [])


class Points(Codec):
    """``points`` at a level: per file (``sensor="auto"``, the table fitted on every scan), or
    as a stream codes its later frames (the sensor fitted once and passed in; at the levels
    that code against a fixed table, the table the codec refitted on the scan passed in too)."""

    def __init__(self, passed: bool, level: int):
        import reccodec
        from reccodec.codecs.points import DEFAULT_LEVEL, FIXED_TABLE_MAX

        self.rc, self.passed, self.level = reccodec, passed, level
        self.fixed = passed and level <= FIXED_TABLE_MAX
        tag = f"-{level}" + (" (default)" if level == DEFAULT_LEVEL else "")
        self.name = f"points {tag}, " + ("stream" if passed else "per file")
        self.sensor, self.table = "auto", None
        self.fitted: list[str] = []

    def prepare(self, a):
        if self.passed:
            from reccodec.codecs.points import fit_table, table_for
            from reccodec.sensor import get_sensor

            xyz = np.ascontiguousarray(a[:, :3])
            self.sensor = get_sensor("auto", points=xyz)
            self.fitted.append(self.sensor.name)
            if self.fixed:
                self.table = fit_table(xyz, table_for(xyz, self.sensor))

    def encode(self, a):
        kw = {"table": self.table} if self.table is not None else {}
        return self.rc.compress(a, codec="points", max_error=E, sensor=self.sensor, latent=False, level=self.level, **kw)

    def decode(self, blob):
        c = self.rc.decompress(blob)
        return c.xyz, c.intensity

    def note(self):
        return f"fitted: {'/'.join(sorted(set(self.fitted)))}" if self.fitted else ""


class Cloudini(Codec):
    name = "Cloudini (pureini)"

    def __init__(self, pureini):
        self.pi = pureini
        self.decoder = pureini.PointcloudDecoder()
        self._enc: dict[int, object] = {}

    def encoder(self, n: int):
        if n not in self._enc:
            pi, F = self.pi, self.pi.FieldType.FLOAT32
            fields = [pi.PointField("x", 0, F, CLOUDINI_XYZ), pi.PointField("y", 4, F, CLOUDINI_XYZ),
                      pi.PointField("z", 8, F, CLOUDINI_XYZ), pi.PointField("intensity", 12, F, CLOUDINI_INTENSITY)]
            info = pi.EncodingInfo(fields=fields, width=n, height=1, point_step=16,
                                   encoding_opt=pi.EncodingOptions.LOSSY, compression_opt=pi.CompressionOption.ZSTD)
            self._enc = {n: pi.PointcloudEncoder(info)}  # one scan's size at a time
        return self._enc[n]

    def encode(self, a):
        return self.encoder(len(a)).encode(np.ascontiguousarray(a, dtype="<f4").data)

    def decode(self, blob):
        raw, _info = self.decoder.decode(blob)
        pts = np.frombuffer(raw, "<f4").reshape(-1, 4)
        return pts[:, :3], pts[:, 3]

    def note(self):
        return f"lossy+zstd, xyz step 2e/sqrt3 = {CLOUDINI_XYZ * 1000:.2f} mm, intensity step {CLOUDINI_INTENSITY:g}"


def _intensity_form(inten: np.ndarray):
    """(dtype, scale) of the smallest zstd-19 form of the intensity: float32 bytes, or the
    integers of a grid the values sit on exactly (bench_points.intensity_anchor's choice)."""
    import zstandard

    z = zstandard.ZstdCompressor(level=19)
    best = (len(z.compress(inten.astype("<f4").tobytes())), "<f4", None)
    for scale in (1.0, 0.01, 1 / 255):
        k = np.round(inten.astype(np.float64) / scale)
        if len(k) and k.min() >= 0 and np.array_equal((k * scale).astype(np.float32), inten.astype(np.float32)):
            dt = "<u1" if k.max() < 256 else "<u2"
            best = min(best, (len(z.compress(k.astype(dt).tobytes())), dt, scale))
    return best[1], best[2]


class Draco(Codec):
    name = "Draco matched + zstd-19 intensity"

    def __init__(self, draco):
        import zstandard

        self.dr = draco
        self.z19, self.dz = zstandard.ZstdCompressor(level=19), zstandard.ZstdDecompressor()
        self.bits, self.form, self.used = 0, ("<f4", None), []

    def prepare(self, a):
        """The smallest quantization bits whose decoded points, both ways, lie within e."""
        xyz = np.ascontiguousarray(a[:, :3])
        self.bits = DRACO_BITS[-1]
        for b in DRACO_BITS:
            pts = np.asarray(self.dr.decode(bytes(self.dr.encode(xyz, quantization_bits=b, compression_level=7))).points)
            if max_error(xyz, pts.reshape(-1, 3)) <= E:
                self.bits = b
                break
        self.used.append(self.bits)
        self.form = _intensity_form(a[:, 3])

    def encode(self, a):
        geo = bytes(self.dr.encode(np.ascontiguousarray(a[:, :3]), quantization_bits=self.bits, compression_level=7))
        dt, scale = self.form
        i = a[:, 3] if scale is None else np.round(a[:, 3].astype(np.float64) / scale)
        return len(geo).to_bytes(4, "little") + geo + self.z19.compress(i.astype(dt).tobytes())

    def decode(self, blob):
        k = int.from_bytes(blob[:4], "little")
        pts = np.asarray(self.dr.decode(blob[4:4 + k]).points, np.float32).reshape(-1, 3)
        dt, scale = self.form
        i = np.frombuffer(self.dz.decompress(blob[4 + k:]), dt)
        return pts, (i if scale is None else (i * scale)).astype(np.float32)

    def note(self):
        return f"q{'/'.join(map(str, sorted(set(self.used))))} level 7" if self.used else ""


class Zstd(Codec):
    lossless = True

    def __init__(self, level: int):
        import zstandard

        self.name = f"zstd-{level} raw float32"
        self.z, self.dz = zstandard.ZstdCompressor(level=level), zstandard.ZstdDecompressor()

    def encode(self, a):
        return self.z.compress(np.ascontiguousarray(a, dtype="<f4").data)

    def decode(self, blob):
        a = np.frombuffer(self.dz.decompress(blob), "<f4").reshape(-1, 4)
        return a[:, :3], a[:, 3]


# --------------------------------------------------------------------------- sources


def simulate(sensor: str, n: int, seed: int, root: Path) -> list[Path]:
    out = root / sensor
    exe = shutil.which("reccodec")
    cmd = [exe] if exe else [sys.executable, "-m", "reccodec"]
    subprocess.run(cmd + ["sim", "--out", str(out), "--scans", str(n), "--seed", str(seed), "--sensor", sensor, "-q"],
                   check=True, stdout=subprocess.DEVNULL)
    return sorted((out / "sequences" / "00" / "velodyne").glob("*.bin"))


def load(f: Path) -> np.ndarray:
    a = np.fromfile(f, "<f4")
    if a.size % 4:
        raise SystemExit(f"bench_realtime: {f} is not float32 x, y, z, intensity")
    return a.reshape(-1, 4)


# --------------------------------------------------------------------------- the codec table


def run_source(files: list[Path], codecs: list[Codec], repeat: int) -> dict:
    rows = {c.name: {k: [] for k in ("bytes", "enc", "dec", "enc_wall", "dec_wall", "mem_enc", "mem_dec", "err")}
            for c in codecs}
    npts = []
    for c in codecs:
        c.reset()
    for fi, f in enumerate(files):
        a = load(f)
        raw = a.nbytes
        npts.append(len(a))
        for c in codecs:
            c.prepare(a)
        enc = interleaved({c.name: (lambda c=c: c.encode(a)) for c in codecs}, repeat)
        dec = interleaved({c.name: (lambda c=c: c.decode(enc[c.name][0])) for c in codecs}, repeat)
        for c in codecs:
            blob, t_enc, w_enc = enc[c.name]
            (xyz, inten), t_dec, w_dec = dec[c.name]
            err = max_error(a[:, :3], xyz)
            if len(xyz) != len(a) or (not c.lossless and err > E) or (c.lossless and err != 0):
                raise SystemExit(f"bench_realtime: {c.name} on {f.name}: {len(xyz)} of {len(a)} points back, "
                                 f"max error {err * 1000:.3f} mm")
            r = rows[c.name]
            r["bytes"].append(len(blob))
            r["enc"].append(t_enc)
            r["dec"].append(t_dec)
            r["enc_wall"].append(w_enc)
            r["dec_wall"].append(w_dec)
            r["err"].append(err)
            r["mem_enc"].append(peak_alloc(lambda: c.encode(a)) / raw)
            r["mem_dec"].append(peak_alloc(lambda: c.decode(blob)) / raw)
        print(f"  [{fi + 1}/{len(files)}] {f.name}: {len(a)} points", file=sys.stderr, flush=True)
    return {"points": npts, "rows": rows, "notes": {c.name: c.note() for c in codecs}}


def summarise(res: dict) -> list[dict]:
    raw = 16 * float(np.mean(res["points"]))
    rows = res["rows"]
    ref = float(np.mean(rows["Cloudini (pureini)"]["bytes"])) if "Cloudini (pureini)" in rows else None
    out = []
    for name, r in rows.items():
        enc, dec = float(np.median(r["enc"])), float(np.median(r["dec"]))
        b = float(np.mean(r["bytes"]))
        out.append({"codec": name, "bytes": b, "vs_cloudini": b / ref if ref else None, "enc_ms": enc, "dec_ms": dec,
                    "enc_wall_ms": float(np.median(r["enc_wall"])), "dec_wall_ms": float(np.median(r["dec_wall"])),
                    "enc_mb_s": raw / enc / 1e3, "dec_mb_s": raw / dec / 1e3,
                    "enc_scans_s": 1e3 / enc, "dec_scans_s": 1e3 / dec,
                    "mem_enc_x": float(np.max(r["mem_enc"])), "mem_dec_x": float(np.max(r["mem_dec"])),
                    "max_err_mm": 1e3 * float(np.max(r["err"])), "note": res["notes"][name]})
    return out


def print_table(title: str, res: dict, summary: list[dict]) -> None:
    n = np.mean(res["points"])
    print(f"\n{title}: {len(res['points'])} scans, mean {n:,.0f} points ({16 * n / 1e6:.2f} MB raw float32 xyzi); "
          f"one thread, per-scan min thread-CPU of the runs, median over scans")
    print(f"{'codec':<34} {'bytes':>9} {'vs Cdn':>6} {'enc ms':>7} {'dec ms':>7} {'enc MB/s':>8} {'dec MB/s':>8} "
          f"{'enc /s':>7} {'x10Hz':>6} {'dec /s':>7} {'mem enc':>7} {'mem dec':>7} {'max err':>8}  note")
    for s in summary:
        vs = f"{s['vs_cloudini']:.3f}" if s["vs_cloudini"] is not None else "-"
        print(f"{s['codec']:<34} {s['bytes']:>9,.0f} {vs:>6} {s['enc_ms']:>7.1f} {s['dec_ms']:>7.1f} "
              f"{s['enc_mb_s']:>8.0f} {s['dec_mb_s']:>8.0f} {s['enc_scans_s']:>7.1f} {s['enc_scans_s'] / SENSOR_HZ:>5.1f}x "
              f"{s['dec_scans_s']:>7.1f} {s['mem_enc_x']:>6.2f}x {s['mem_dec_x']:>6.2f}x {s['max_err_mm']:>6.2f}mm  {s['note']}")


# --------------------------------------------------------------------------- where the encode goes


def _stage_hooks():
    """(module, attribute, stage, parent) of the functions the ``points`` encode passes through."""
    from reccodec import container
    from reccodec.api import encode as api_encode
    from reccodec.codecs import points
    from reccodec.codecs.points import core, fallback, intensity, path, payload, ring
    from reccodec.search import place

    return [
        (api_encode, "get_sensor", "sensor fit (get_sensor auto)", None),
        (points, "table_for", "laser table (table_for)", None),
        (points, "encode_payload", "payload.encode", None),
        (payload, "_rings", "rings (table lookup, or assignment + refit)", "payload.encode"),
        (payload, "assign", "ring assignment + table refit", "rings (table lookup, or assignment + refit)"),
        (ring, "firing_rings", "firing order rings", "ring assignment + table refit"),
        (payload, "firing_rings", "firing order rings (fixed table)", "rings (table lookup, or assignment + refit)"),
        (path.Lookup, "rings", "elevation lookup (fixed table)", "rings (table lookup, or assignment + refit)"),
        (ring, "_fit_given", "fit to given rings", "ring assignment + table refit"),
        (ring, "_assign_nearest", "nearest-laser assignment", "ring assignment + table refit"),
        (payload, "azimuth_step", "azimuth step", "payload.encode"),
        (path, "phase_sums", "laser phases", "payload.encode"),
        (path, "ring_points", "quantize + coding order (path)", "payload.encode"),
        (fallback, "grid", "fallback grid", "payload.encode"),
        (fallback, "sort_order", "fallback sort", "payload.encode"),
        (intensity, "to_ints", "intensity to integers", "payload.encode"),
        (core, "encode", "range coder (core.encode)", "payload.encode"),
        (fallback, "fit_tables", "fallback tables", "payload.encode"),
        (fallback, "encode", "fallback ANS", "payload.encode"),
        (payload, "_value_crc", "value CRC", "payload.encode"),
        (api_encode, "latent_descriptor", "latent descriptor (RecNet)", None),
        (place, "place_header", "place code", None),
        (container, "pack_frame", "frame (pack_frame)", None),
    ]


@contextmanager
def stage_timer(acc: dict):
    """Wrap the stage functions so that each call adds its thread-CPU seconds to ``acc[stage]``."""
    saved = []

    def wrap(fn, stage):
        def timed_call(*a, **kw):
            t = time.thread_time()
            try:
                return fn(*a, **kw)
            finally:
                acc[stage] = acc.get(stage, 0.0) + time.thread_time() - t
        return timed_call

    try:
        for mod, attr, stage, _parent in _stage_hooks():
            if hasattr(mod, attr):
                saved.append((mod, attr, getattr(mod, attr)))
                setattr(mod, attr, wrap(getattr(mod, attr), stage))
        yield acc
    finally:
        for mod, attr, fn in reversed(saved):
            setattr(mod, attr, fn)


def stage_breakdown(files: list[Path], repeat: int) -> dict:
    """Per configuration: the medians over scans of each stage's per-scan minimum (ms)."""
    import reccodec
    from reccodec.sensor import get_sensor

    configs = {"-5, sensor=auto, latent=False": ("auto", False, 5), "-5, sensor passed in, latent=False": ("fit", False, 5),
               "-1, sensor and table passed in, latent=False": ("fit", False, 1),
               "-1, sensor and table passed in, latent=True": ("fit", True, 1),
               "-5, sensor=auto, latent=True": ("auto", True, 5)}
    per: dict = {k: {} for k in configs}
    fit_alone = []
    from reccodec.codecs.points import fit_table, table_for

    for f in files:
        a = load(f)
        xyz = np.ascontiguousarray(a[:, :3])
        sens, t_fit, _ = timed(lambda: get_sensor("auto", points=xyz), repeat)
        fit_alone.append(t_fit)
        table = fit_table(xyz, table_for(xyz, sens))
        runs = {}
        for key, (sensor, latent, level) in configs.items():
            kw = {"level": level, "latent": latent, "sensor": sens if sensor == "fit" else "auto"}
            if sensor == "fit" and level == 1 and table is not None:
                kw["table"] = table
            runs[key] = kw
        best: dict = {key: {} for key in runs}
        for kw in runs.values():
            reccodec.compress(a, codec="points", max_error=E, **kw)  # warm-up (model load)
        for _ in range(repeat):
            for key, kw in runs.items():
                acc: dict = {}
                with stage_timer(acc):
                    t = time.thread_time()
                    reccodec.compress(a, codec="points", max_error=E, **kw)
                    acc["total"] = time.thread_time() - t
                for k, v in acc.items():
                    best[key][k] = min(best[key].get(k, float("inf")), v)
        for key, b in best.items():
            for k, v in b.items():
                per[key].setdefault(k, []).append(1e3 * v)
    out = {key: {k: float(np.median(v)) for k, v in d.items()} for key, d in per.items()}
    out["get_sensor('auto') alone"] = {"total": float(np.median(fit_alone))}
    return out


def print_stages(title: str, st: dict) -> None:
    hooks = _stage_hooks()
    print(f"\n{title}: where the points encode goes (ms thread-CPU, median over scans of the per-scan min; "
          f"the hooks add a few µs a call)")
    alone = st["get_sensor('auto') alone"]["total"]
    print(f"  get_sensor('auto', points=xyz) alone: {alone:.1f} ms")
    for key, d in st.items():
        if key.startswith("get_sensor"):
            continue
        tot = d["total"]
        print(f"  {key}: total {tot:.1f} ms")
        children: dict = {}
        for _m, _a, stage, parent in hooks:
            children.setdefault(parent, []).append(stage)

        def show(parent, indent):
            kids = [s for s in children.get(parent, []) if d.get(s, 0.0) > 0]
            for s in kids:
                print(f"    {'  ' * indent}{s:<{46 - 2 * indent}} {d[s]:>7.2f} ms {100 * d[s] / tot:>5.1f}%")
                show(s, indent + 1)
            if parent is not None and kids and parent in d:
                rest = d[parent] - sum(d[s] for s in kids)
                print(f"    {'  ' * indent}{'(the rest of ' + parent + ')':<{46 - 2 * indent}} {rest:>7.2f} ms "
                      f"{100 * rest / tot:>5.1f}%")

        show(None, 0)
        rest = tot - sum(d.get(s, 0.0) for s in children[None])
        print(f"    {'(the rest: input checks, header, numpy glue)':<46} {rest:>7.2f} ms {100 * rest / tot:>5.1f}%")


# --------------------------------------------------------------------------- the archive path


CLOUDINI_LOOP = """
import math, sys, numpy as np, pureini
e, out = float(sys.argv[1]), sys.argv[2]
r = 2 * e / math.sqrt(3)
F = pureini.FieldType.FLOAT32
fields = [pureini.PointField("x", 0, F, r), pureini.PointField("y", 4, F, r), pureini.PointField("z", 8, F, r),
          pureini.PointField("intensity", 12, F, 0.001)]
with open(out, "wb") as w:
    for f in sys.argv[3:]:
        a = np.fromfile(f, "<f4")
        info = pureini.EncodingInfo(fields=fields, width=a.size // 4, height=1, point_step=16,
                                    encoding_opt=pureini.EncodingOptions.LOSSY,
                                    compression_opt=pureini.CompressionOption.ZSTD)
        b = pureini.PointcloudEncoder(info).encode(a.data)
        w.write(len(b).to_bytes(4, "little") + b)
"""


def archive_path(files: list[Path], repeat: int, runs: int = 2) -> dict:
    """The archive command against a Cloudini loop on the same files: whole processes (wall,
    min of ``runs``, on all the files and on the first one), then in this process through
    :mod:`reccodec.batch` (thread-CPU, min of ``repeat``, interleaved)."""
    exe = shutil.which("reccodec")
    rec = [exe] if exe else [sys.executable, "-m", "reccodec"]
    out: dict = {}
    res: dict = {"scans": len(files)}
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        for label, sub in (("all", files), ("one", files[:1])):
            src = d / f"in_{label}"
            src.mkdir()
            for f in sub:
                shutil.copy(f, src / f.name)
            names = [str(src / f.name) for f in sub]
            cmds = {"reccodec": rec + ["compress", "-r", str(src), "-o", str(d / f"{label}.rec"), "--codec", "points",
                                       "-T", "1", "-q", "-f"],
                    "cloudini": [sys.executable, "-c", CLOUDINI_LOOP, str(E), str(d / f"{label}.cdn"), *names]}
            for who, cmd in cmds.items():
                best = float("inf")
                for _ in range(runs):
                    t0 = time.perf_counter()
                    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, env=dict(os.environ, OMP_NUM_THREADS="1"))
                    best = min(best, time.perf_counter() - t0)
                size = (d / f"{label}.{'rec' if who == 'reccodec' else 'cdn'}").stat().st_size
                out[(who, label)] = (best, size)
        n = len(files)
        for who in ("reccodec", "cloudini"):
            t_all, size = out[(who, "all")]
            t_one = out[(who, "one")][0]
            marg = (t_all - t_one) / (n - 1) if n >= 3 and t_all > t_one else None  # fewer scans: startup noise
            res[who] = {"wall_s": t_all, "bytes": size, "scans_s": n / t_all, "one_scan_s": t_one,
                        "marginal_ms": None if marg is None else 1e3 * marg}
        res["library"] = library_archive(d / "in_all", d, repeat)
    return res


def library_archive(src: Path, d: Path, repeat: int) -> dict:
    """Thread-CPU ms per scan of ``reccodec.batch.create_archive`` (one thread, in this process,
    the sensor resolved once as the command does), with and without the descriptors, against
    reading the same files and Cloudini-encoding them into one file."""
    from reccodec import batch
    from reccodec.api.options import CompressOptions

    cdn = Cloudini(importlib.import_module("pureini"))
    items, _meta = batch.collect_inputs([str(src)])

    def rec(latent: bool):
        def go():
            cfg = batch.EncodeConfig.from_options(
                CompressOptions.build(None, codec="points", max_error=E, sensor="auto", latent=latent))
            cfg.sensor = batch.resolve_sensor(items, cfg)
            return batch.create_archive(items, str(d / f"lib_{latent}.rec"), cfg, threads=1, force=True)
        return go

    def loop():
        with open(d / "lib.cdn", "wb") as w:
            for it in items:
                a = np.fromfile(it.path, "<f4").reshape(-1, 4)
                b = cdn.encode(a)
                w.write(len(b).to_bytes(4, "little") + b)

    t = interleaved({"reccodec, descriptors (the command's default)": rec(True), "reccodec --no-latent": rec(False),
                     "cloudini loop": loop}, repeat)
    n = len(items)
    sizes = {"reccodec, descriptors (the command's default)": (d / "lib_True.rec").stat().st_size,
             "reccodec --no-latent": (d / "lib_False.rec").stat().st_size, "cloudini loop": (d / "lib.cdn").stat().st_size}
    return {k: {"ms_per_scan": v[1] / n, "scans_s": 1e3 * n / v[1], "bytes": sizes[k]} for k, v in t.items()}


def print_archive(title: str, r: dict) -> None:
    a, c = r["reccodec"], r["cloudini"]
    fmt = lambda v: "n/a" if v is None else f"{v:.1f}"  # noqa: E731
    print(f"\n{title}: archive path on {r['scans']} scans")
    print("  whole processes (wall, min of 2 runs; marginal = (t_N - t_1)/(N - 1), from 3 scans)")
    print(f"  {'':<56} {'bytes':>11} {'wall s':>7} {'scans/s':>8} {'1 scan s':>8} {'marginal ms':>11}")
    for lab, x in (("reccodec compress -r DIR -o X.rec --codec points -T 1", a),
                   ("python loop: read .bin, Cloudini-encode, write", c)):
        print(f"  {lab:<56} {x['bytes']:>11,} {x['wall_s']:>7.2f} {x['scans_s']:>8.1f} {x['one_scan_s']:>8.2f} "
              f"{fmt(x['marginal_ms']):>11}")
    ratio = ("n/a" if a["marginal_ms"] is None or c["marginal_ms"] is None
             else f"{a['marginal_ms'] / c['marginal_ms']:.2f}x")
    print(f"  archive / Cloudini: bytes {a['bytes'] / c['bytes']:.3f}x; wall {a['wall_s'] / c['wall_s']:.2f}x; "
          f"marginal per scan {ratio}")
    lib = r["library"]
    ref = lib["cloudini loop"]
    print("  in this process (reccodec.batch.create_archive, -T 1; thread-CPU, min of the runs, interleaved)")
    print(f"  {'':<56} {'bytes':>11} {'ms/scan':>8} {'scans/s':>8} {'x10Hz':>6} {'time vs Cdn':>11}")
    for k, v in lib.items():
        print(f"  {k:<56} {v['bytes']:>11,} {v['ms_per_scan']:>8.1f} {v['scans_s']:>8.1f} "
              f"{v['scans_s'] / SENSOR_HZ:>5.1f}x {v['ms_per_scan'] / ref['ms_per_scan']:>10.2f}x")


# --------------------------------------------------------------------------- -T


def threads_split(files: list[Path], levels, repeat: int, n: int) -> dict:
    """Wall ms per scan of one file's ``reccodec.compress`` (the descriptors on, as the command's
    default) and ``reccodec.decompress`` with ``-T 1`` and ``-T n`` (reccodec.threads), the runs
    interleaved, median over scans of the per-scan minimum; the bytes are checked equal."""
    import reccodec
    from reccodec.threads import set_codec_threads

    out = {}
    for lv in levels:
        rows = {"enc 1": [], f"enc {n}": [], "dec 1": [], f"dec {n}": []}
        for f in files:
            a = load(f)
            blobs = {}
            best = {k: float("inf") for k in rows}
            for _ in range(repeat):
                for t in (1, n):
                    set_codec_threads(t)
                    t0 = time.perf_counter()
                    blobs[t] = reccodec.compress(a, codec="points", max_error=E, level=lv)
                    best[f"enc {t}"] = min(best[f"enc {t}"], time.perf_counter() - t0)
                    t0 = time.perf_counter()
                    reccodec.decompress(blobs[t])
                    best[f"dec {t}"] = min(best[f"dec {t}"], time.perf_counter() - t0)
            set_codec_threads(1)
            if blobs[1] != blobs[n]:
                raise SystemExit(f"level {lv}: -T {n} changed the bytes of {f}")
            for k, v in best.items():
                rows[k].append(1e3 * v)
        out[lv] = {k: float(np.median(v)) for k, v in rows.items()}
    return out


def print_threads(title: str, r: dict, n: int) -> None:
    print(f"\n{title}: one file with -T 1 and -T {n} (wall ms, descriptors on; the same bytes)")
    print(f"  {'level':<7} {'enc -T 1':>9} {f'enc -T {n}':>9} {'speed-up':>9} {'dec -T 1':>9} {f'dec -T {n}':>9} {'speed-up':>9}")
    for lv, v in r.items():
        print(f"  {lv:<7} {v['enc 1']:>9.1f} {v[f'enc {n}']:>9.1f} {v['enc 1'] / v[f'enc {n}']:>8.2f}x "
              f"{v['dec 1']:>9.1f} {v[f'dec {n}']:>9.1f} {v['dec 1'] / v[f'dec {n}']:>8.2f}x")


# --------------------------------------------------------------------------- main


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--limit", type=int, default=None, help="scans per source (default: 10 real, 2 simulated)")
    ap.add_argument("--repeat", type=int, default=5, help="timed runs per scan and codec (minimum kept)")
    ap.add_argument("--sensors", default=",".join(SOURCES), help=f"comma-separated sources from {', '.join(SOURCES)}")
    ap.add_argument("--data", default=str(KITTI), help="folder of the real KITTI .bin scans")
    ap.add_argument("--seed", type=int, default=0, help="simulation seed")
    ap.add_argument("--no-archive", action="store_true", help="skip the archive-path comparison")
    ap.add_argument("--no-stages", action="store_true", help="skip the encode-stage breakdown")
    ap.add_argument("--levels", default="1,5,9", help="points levels to run (comma-separated, 1..9)")
    ap.add_argument("--threads", type=int, default=min(os.cpu_count() or 1, 2),
                    help="-T of the one-file split comparison (default 2 where there are 2 cores; 1 skips it)")
    ap.add_argument("--json", metavar="OUT", help="also write every figure to this JSON file")
    args = ap.parse_args()
    args.levels = [int(v) for v in args.levels.split(",") if v.strip()]
    sources = [s.strip().lower() for s in args.sensors.split(",") if s.strip()]
    unknown = [s for s in sources if s not in SOURCES]
    if unknown:
        ap.error(f"unknown source {', '.join(unknown)}; choose from {', '.join(SOURCES)}")

    pureini = need("pureini", "the Cloudini reference")
    need("zstandard", "the zstd rows")
    need("scipy", "the error check")
    draco = optional("DracoPy", "Draco")
    from reccodec.runtime import keep_freed_memory
    from reccodec.threads import limit_process_threads

    limit_process_threads(1, load_torch=True)
    keep_freed_memory()  # as the reccodec command does

    codecs: list[Codec] = [Points(passed, lv) for passed in (True, False) for lv in args.levels] + [Cloudini(pureini)]
    if draco is not None:
        codecs.append(Draco(draco))
    codecs += [Zstd(3), Zstd(19)]

    print(f"machine: {machine()}")
    print(f"bound e = {E * 100:g} cm; raw cloud = float32 x, y, z, intensity (16 B a point); "
          f"{args.repeat} timed runs per scan and codec; scans/s vs a {SENSOR_HZ:g} Hz sensor")
    report: dict = {"machine": machine(), "repeat": args.repeat, "sources": {}}
    with tempfile.TemporaryDirectory(prefix="bench_realtime_") as tmp:
        for src in sources:
            if src == "kitti":
                limit = args.limit or 10
                files = sorted(Path(args.data).glob("*.bin"))[:limit]
                title = f"KITTI 00 ({args.data})"
            elif src == "fixtures":
                files = sorted(FIXTURES.glob("*.bin"))[: args.limit or 3]
                title = "fixtures (KITTI 00)"
            else:
                limit = args.limit or 2
                print(f"simulating {limit} {src} scans ...", file=sys.stderr, flush=True)
                files = simulate(src, limit, args.seed, Path(tmp))
                title = f"simulated {src} (reccodec sim --seed {args.seed})"
            if not files:
                print(f"\n{title}: no scans found, skipped")
                continue
            print(f"{title} ...", file=sys.stderr, flush=True)
            res = run_source(files, codecs, args.repeat)
            summary = summarise(res)
            print_table(title, res, summary)
            entry = {"files": [str(f) for f in files], "points": res["points"], "summary": summary,
                     "per_scan": res["rows"]}
            if not args.no_stages:
                st = stage_breakdown(files, args.repeat)
                print_stages(title, st)
                entry["stages_ms"] = st
            # the archive path before the -T N runs: after them its one-thread descriptors
            # measured up to 1.4x slower in this process (74 against 102 ms a scan)
            if not args.no_archive:
                ar = archive_path(files, args.repeat)
                print_archive(title, ar)
                entry["archive"] = ar
            if args.threads > 1:
                tr = threads_split(files, args.levels, args.repeat, args.threads)
                print_threads(title, tr, args.threads)
                entry["threads"] = tr
            report["sources"][src] = entry
            sys.stdout.flush()
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1, default=float))
        print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
