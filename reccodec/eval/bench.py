"""Rate–distortion benchmark of reccodec against classical baselines (:mod:`reccodec.eval.baselines`).

For every scan and codec setting: bytes per scan, bits per input point, encode/decode time and
every metric of :func:`reccodec.eval.metrics.evaluate` against two references:

* ``vs_original``  — the input cloud (all finite points), the paper's Table II protocol;
* ``vs_projected`` — the input projected to the sensor's range image (eq. 1, nearest point per
  pixel) and unprojected at pixel centres: the best any range-image codec at that resolution
  can reach, so the fairer reference for ``range``/``recnet``/lossless-image codecs.

Outputs: ``results.json`` (records + summary, schema inside), ``results.md`` (tables of means,
the paper's Table III bandwidth layout and Table II layout) and rate–distortion PNG plots.
Everything but the timing fields is deterministic.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import statistics
import sys
import time
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .baselines import BenchCodec, recnet_loss_variants
from .metrics import KITTI_PEAK, evaluate
from ..errors import one_line
from ..projection import project, unproject
from ..sensor import Sensor, get_sensor
from ..threads import one_thread_env, torch_threads

__all__ = [
    "SCHEMA",
    "SCHEMA_VERSION",
    "TIMING_FIELDS",
    "ScanData",
    "collect_inputs",
    "load_scan",
    "run_bench",
    "summarize",
    "bandwidth_rows",
    "render_markdown",
    "write_outputs",
    "single_threaded",
]

SCHEMA_VERSION = 1
KITTI00_FRAMES = 4541  # frames in KITTI odometry sequence 00
RATE_HZ = 10.0  # HDL-64E scan rate
TIMING_FIELDS = ("encode_ms", "decode_ms", "timing_repeats")
METRIC_KEYS = (
    "corr_ref_to_test",
    "corr_test_to_ref",
    "chamfer",
    "d1_psnr",
    "hausdorff",
    "mse_ref_to_test",
    "mse_test_to_ref",
    "geom_sim",
    "norm_sim",
    "curv_sim",
    "n_ref",
    "n_test",
)
REFERENCES = ("vs_original", "vs_projected")
# Table II of the paper (KITTI): Corr@0.5m, GeomSim, NormSim, CurvSim in %
PAPER_TABLE2 = {
    "Downsampled": (76.2, 23.4, 80.3, 17.7),
    "L_MSE": (68.8, 64.2, 80.7, 25.0),
    "L_MSE + L_grad": (69.2, 65.9, 81.4, 27.8),
}

_METRIC_DOC = {
    "corr_ref_to_test": "Corr@tau: fraction of reference points with a decoded point within tau (headline, the paper's Corr@0.5m)",
    "corr_test_to_ref": "Corr@tau the other way: fraction of decoded points with a reference point within tau",
    "chamfer": "Chamfer distance in metres: mean NN distance ref->test and test->ref, averaged (not squared)",
    "d1_psnr": "D1 PSNR in dB (MPEG pc_error): 10*log10(3*peak^2 / max(mse_ref_to_test, mse_test_to_ref))",
    "hausdorff": "symmetric Hausdorff distance in metres (max of both directed max NN distances)",
    "mse_ref_to_test": "mean squared NN distance ref->test (m^2)",
    "mse_test_to_ref": "mean squared NN distance test->ref (m^2)",
    "geom_sim": "PointSSIM geometry similarity in [0,1] (Alexiou & Ebrahimi 2020), symmetric; null with --no-ssim",
    "norm_sim": "PointSSIM normal similarity in [0,1]; null with --no-ssim",
    "curv_sim": "PointSSIM curvature similarity in [0,1]; null with --no-ssim",
    "n_ref": "points in the reference cloud",
    "n_test": "points in the decoded cloud",
}

SCHEMA = {
    "version": f"integer schema version ({SCHEMA_VERSION}); bumped on incompatible changes",
    "config": "run settings: sensor, tau, peak, ssim, repeats, threads, library versions, codecs, scans, notes",
    "records": {
        "_": "one record per (scan, codec setting), scans in sorted path order, codecs in registry order",
        "scan": "input path as given (normalised)",
        "scan_index": "0-based index of the scan in the sorted input list",
        "codec": "codec setting name, e.g. range-e0.01, voxel-0.75, draco-q11",
        "family": "codec family (one plot curve): recnet, recnet-prior, recnet-loss, range, voxel, png16, jpegxl, zstd19, coldelta-zstd, draco, raw-zstd",
        "setting": "human-readable params",
        "params": "codec parameters (dict)",
        "n_input": "finite input points",
        "n_projected": "points of the projected reference (occupied range-image pixels)",
        "n_decoded": "points decoded",
        "bytes": "encoded size in bytes (range/recnet: the whole .rec frame; image/voxel/draco/raw: the bare payload)",
        "bits_per_point": "8*bytes / n_input",
        "compression_ratio": "12*n_input (xyz float32) / bytes",
        "encode_ms": "TIMING (not deterministic): median wall time of encode(points), points -> bytes, single-threaded",
        "decode_ms": "TIMING (not deterministic): median wall time of decode(bytes) -> points",
        "timing_repeats": "TIMING: number of timed calls behind the medians",
        "vs_original": {"_": "metrics of the decoded cloud against the original input cloud", **_METRIC_DOC},
        "vs_projected": {"_": "metrics against the projected cloud (range image unprojected at pixel centres)", **_METRIC_DOC},
    },
    "summary": {
        "_": "one row per codec setting: identity fields, n_scans, and for every numeric record field "
        "(dotted names for vs_*) an object {mean, std} over scans (population std; null if any value is null)",
    },
    "encoding": "non-finite floats are written as the strings \"inf\", \"-inf\", \"nan\"",
}


# ----------------------------------------------------------------------------- inputs
def _is_point_file(path: str) -> bool:
    from ..formats import format_for_path

    try:
        format_for_path(path)
        return True
    except Exception:
        return False


def collect_inputs(paths) -> list[str]:
    """Files as given plus point files found recursively in directories; sorted, unique."""
    out: set[str] = set()
    for p in paths:
        p = os.path.normpath(os.fspath(p))
        if os.path.isdir(p):
            out.update(os.path.normpath(str(f)) for f in Path(p).rglob("*") if f.is_file() and _is_point_file(str(f)))
        elif os.path.exists(p):
            out.add(p)
        else:
            raise FileNotFoundError(f"{p}: no such file or directory")
    return sorted(out)


@dataclass
class ScanData:
    path: str
    xyz: np.ndarray  # finite input points, float32 N×3
    projected: np.ndarray  # projected reference, float32 M×3


def load_scan(path: str, sensor: Sensor) -> ScanData:
    """Read a scan, drop non-finite points, and build the projected reference."""
    from ..formats import read_points

    xyz = read_points(path).xyz
    xyz = np.ascontiguousarray(xyz[np.isfinite(xyz).all(axis=1)], dtype=np.float32)
    proj = unproject(project(xyz, sensor).range, sensor)
    return ScanData(path, xyz, proj)


# ----------------------------------------------------------------------------- running
@contextmanager
def single_threaded(import_torch: bool = False):
    """One thread for OpenMP/BLAS (env; effective for libraries loaded later) and torch, with
    fixed numpy/torch seeds; previous thread count, env and RNG states are restored on exit."""
    with one_thread_env(), ExitStack() as pools:
        np_state = np.random.get_state()
        np.random.seed(0)
        torch = None
        if import_torch or "torch" in sys.modules:
            try:
                import torch
            except Exception:
                torch = None
        if torch is not None:
            t_state = torch.random.get_rng_state()
            pools.enter_context(torch_threads(1))
            torch.manual_seed(0)
        try:
            yield
        finally:
            np.random.set_state(np_state)
            if torch is not None:
                torch.random.set_rng_state(t_state)




def _timed(fn, arg, repeats: int, budget_s: float = 0.5):
    """(result, median ms, calls): at least one call, up to ``repeats`` within ``budget_s``."""
    times, result, total = [], None, 0.0
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        result = fn(arg)
        dt = time.perf_counter() - t0
        times.append(dt)
        total += dt
        if total > budget_s:
            break
    return result, 1e3 * statistics.median(times), len(times)


def _digest(a: np.ndarray) -> bytes:
    a = np.ascontiguousarray(a, dtype=np.float32)
    return hashlib.sha1(str(a.shape).encode() + a.tobytes()).digest()


def _clean_metrics(m: dict) -> dict:
    return {k: (None if m.get(k) is None else (int(m[k]) if k.startswith("n_") else float(m[k]))) for k in METRIC_KEYS}


def run_bench(
    paths: list[str],
    codecs: list[BenchCodec],
    *,
    sensor: "str | Sensor" = "kitti-hdl64",
    ssim: bool = True,
    tau: float = 0.5,
    peak: float = KITTI_PEAK,
    repeats: int = 3,
    progress: bool = True,
    note: Callable[[str], None] | None = None,
) -> tuple[list[dict], list[dict], list[BenchCodec]]:
    """Run every codec on every scan; returns (records, per-scan info, codecs that ran).

    A codec whose first encode/decode raises (e.g. a learned codec without weights) is skipped
    with a note. Metrics of identical decoded clouds (e.g. the lossless image codecs) are
    computed once.
    """
    from tqdm import tqdm

    note = note or (lambda m: print(f"reccodec bench: note: {m}", file=sys.stderr))
    codecs = list(codecs)

    sens = get_sensor(sensor)
    records: list[dict] = []
    scans_info: list[dict] = []
    bar = tqdm(total=len(paths) * len(codecs), desc="bench", unit="run", file=sys.stderr, disable=not progress, leave=False)
    try:
        for si, path in enumerate(paths):
            scan = load_scan(path, sens)
            scans_info.append({"scan": path, "n_input": int(len(scan.xyz)), "n_projected": int(len(scan.projected))})
            cache: dict[tuple, dict] = {}
            if si == 0:  # warm-up (lazy imports, model loading); a codec that fails here is skipped
                usable = []
                for codec in codecs:
                    try:
                        codec.decode(codec.encode(scan.xyz))
                        usable.append(codec)
                    except Exception as exc:
                        note(f"{codec.name}: skipped ({one_line(exc, typed=True)})")
                        bar.total -= len(paths)
                codecs = usable
            for codec in codecs:
                bar.set_postfix_str(f"{os.path.basename(path)} {codec.name}", refresh=False)
                data, enc_ms, n_enc = _timed(codec.encode, scan.xyz, repeats)
                dec, dec_ms, n_dec = _timed(codec.decode, data, repeats)
                dec = np.ascontiguousarray(np.asarray(dec, dtype=np.float32).reshape(-1, 3))
                key = _digest(dec)
                rec = {
                    "scan": path,
                    "scan_index": si,
                    "codec": codec.name,
                    "family": codec.family,
                    "setting": codec.setting,
                    "params": dict(codec.params),
                    "n_input": int(len(scan.xyz)),
                    "n_projected": int(len(scan.projected)),
                    "n_decoded": int(len(dec)),
                    "bytes": int(len(data)),
                    "bits_per_point": 8.0 * len(data) / max(len(scan.xyz), 1),
                    "compression_ratio": 12.0 * len(scan.xyz) / max(len(data), 1),
                    "encode_ms": enc_ms,
                    "decode_ms": dec_ms,
                    "timing_repeats": min(n_enc, n_dec),
                }
                for ref_name, ref in (("vs_original", scan.xyz), ("vs_projected", scan.projected)):
                    ck = (ref_name, key)
                    if ck not in cache:
                        cache[ck] = _clean_metrics(evaluate(ref, dec, tau=tau, peak=peak, ssim=ssim))
                    rec[ref_name] = dict(cache[ck])
                records.append(rec)
                bar.update(1)
    finally:
        bar.close()
    return records, scans_info, codecs


# ----------------------------------------------------------------------------- summary
def _numeric_fields(rec: dict) -> list[str]:
    keys = [k for k, v in rec.items() if isinstance(v, (int, float)) and not isinstance(v, bool) and k != "scan_index"]
    for ref in REFERENCES:
        keys += [f"{ref}.{k}" for k in METRIC_KEYS]
    return keys


def _get(rec: dict, key: str):
    if "." in key:
        a, b = key.split(".", 1)
        return rec[a][b]
    return rec[key]


def _mean_std(vals) -> dict:
    if not vals or any(v is None for v in vals):
        return {"mean": None, "std": None}
    a = np.asarray(vals, dtype=np.float64)
    if not np.isfinite(a).all():
        m = float(np.mean(a)) if not np.isnan(a).any() else float("nan")
        return {"mean": m, "std": float("nan")}
    return {"mean": float(a.mean()), "std": float(a.std())}


def summarize(records: list[dict]) -> list[dict]:
    """Mean and population std over scans of every numeric field, per codec setting."""
    order: list[str] = []
    groups: dict[str, list[dict]] = {}
    for r in records:
        if r["codec"] not in groups:
            order.append(r["codec"])
            groups[r["codec"]] = []
        groups[r["codec"]].append(r)
    out = []
    for name in order:
        rs = groups[name]
        row = {k: rs[0][k] for k in ("codec", "family", "setting", "params")}
        row["n_scans"] = len(rs)
        for key in _numeric_fields(rs[0]):
            row[key] = _mean_std([_get(r, key) for r in rs])
        out.append(row)
    return out


def bandwidth_rows(summary: list[dict], n_scans: int, rate_hz: float = RATE_HZ, seq_frames: int = KITTI00_FRAMES) -> list[dict]:
    """Paper Table III quantities per codec: kB per scan, kB/s at ``rate_hz``, and the size of
    the benchmarked sequence and of a ``seq_frames``-frame sequence (kB = 1000 B, MB = 10^6 B)."""
    rows = []
    for s in summary:
        b = s["bytes"]["mean"]
        rows.append(
            {
                "codec": s["codec"],
                "family": s["family"],
                "kB_per_scan": b / 1e3,
                "kB_per_s": b * rate_hz / 1e3,
                "MB_benchmarked": b * n_scans / 1e6,
                "MB_kitti00": b * seq_frames / 1e6,
            }
        )
    return rows


# ----------------------------------------------------------------------------- markdown
def _f(v, fmt: str, scale: float = 1.0) -> str:
    if v is None:
        return "–"
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "−inf"
    return format(v * scale, fmt)


def _ms(cell: dict, fmt: str, scale: float = 1.0, std: bool = True) -> str:
    m, s = cell["mean"], cell["std"]
    out = _f(m, fmt, scale)
    if std and m is not None and s is not None and math.isfinite(m) and math.isfinite(s):
        out += " ± " + _f(s, fmt, scale)
    return out


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return lines


def _metric_table(summary: list[dict], ref: str, ssim: bool) -> list[str]:
    header = ["Codec", "Corr@τ ref→dec [%]", "Corr@τ dec→ref [%]", "Chamfer [m]", "D1 PSNR [dB]", "Hausdorff [m]"]
    if ssim:
        header += ["GeomSim [%]", "NormSim [%]", "CurvSim [%]"]
    header += ["points (ref / dec)"]
    rows = []
    for s in summary:
        g = lambda k: s[f"{ref}.{k}"]  # noqa: E731
        row = [
            s["codec"],
            _ms(g("corr_ref_to_test"), ".1f", 100),
            _ms(g("corr_test_to_ref"), ".1f", 100),
            _ms(g("chamfer"), ".4f"),
            _ms(g("d1_psnr"), ".2f"),
            _ms(g("hausdorff"), ".3f"),
        ]
        if ssim:
            row += [_ms(g("geom_sim"), ".1f", 100), _ms(g("norm_sim"), ".1f", 100), _ms(g("curv_sim"), ".1f", 100)]
        row.append(f"{_f(g('n_ref')['mean'], '.0f')} / {_f(g('n_test')['mean'], '.0f')}")
        rows.append(row)
    return _table(header, rows)


def table2_rows(summary: list[dict]) -> list[tuple[str, dict | None]]:
    """Paper Table II rows (label, summary row or None): voxel 0.75 m, L_MSE, L_MSE + L_∂."""
    by = {s["codec"]: s for s in summary}
    return [
        ("Downsampled", by.get("voxel-0.75")),
        ("L_MSE", by.get("recnet-mse")),
        ("L_MSE + L_grad", by.get("recnet-mse-grad")),
    ]


def render_markdown(summary: list[dict], config: dict) -> str:
    """The results.md text: rate/speed/quality tables, bandwidth (Table III), Table II layout."""
    ssim = bool(config.get("ssim"))
    n_scans = len(config.get("scans", []))
    tau = config.get("tau", 0.5)
    sens = config.get("sensor", {})
    L = ["# reccodec benchmark", ""]
    L.append(
        f"{n_scans} scan(s), sensor {sens.get('name')} ({sens.get('height')}×{sens.get('width')}), "
        f"τ = {tau:g} m, D1 peak {config.get('peak'):g} m, PointSSIM {'on' if ssim else 'off (--no-ssim)'}. "
        "Values are mean ± population std over scans."
    )
    L += [
        "",
        "References: **vs original** = the input cloud (every finite point; the paper's Table II protocol). "
        f"**vs projected** = the input projected to the {sens.get('height')}×{sens.get('width')} range image "
        "(eq. 1, nearest point per pixel) and unprojected at pixel centres — the best a range-image codec at "
        "this resolution can reach, so the fairer reference for range / recnet / lossless-image codecs. "
        "Corr@τ ref→dec (the headline) is the share of reference points with a decoded point within τ; "
        "Chamfer is the mean of both directed mean NN distances (not squared); D1 PSNR uses "
        "max(MSE_A, MSE_B) (MPEG pc_error).",
        "",
        "Bytes: range/recnet/points = whole `.rec` frame (header included); image, voxel, Draco, raw = bare payload. "
        "Timings are single-threaded medians (encode = points → bytes including projection; decode = bytes → points) "
        "and are the only non-deterministic columns.",
        "",
        "## Rate, speed and headline quality",
        "",
    ]
    header = [
        "Codec",
        "Family",
        "Setting",
        "Bytes/scan",
        "bits/pt",
        "Enc [ms]",
        "Dec [ms]",
        "Corr orig [%]",
        "Chamfer orig [m]",
        "D1 orig [dB]",
        "Corr proj [%]",
        "Chamfer proj [m]",
        "D1 proj [dB]",
    ]
    rows = []
    for s in summary:
        rows.append(
            [
                s["codec"],
                s["family"],
                s["setting"],
                _ms(s["bytes"], ",.0f"),
                _ms(s["bits_per_point"], ".3f", std=False),
                _ms(s["encode_ms"], ".1f", std=False),
                _ms(s["decode_ms"], ".1f", std=False),
                _ms(s["vs_original.corr_ref_to_test"], ".1f", 100),
                _ms(s["vs_original.chamfer"], ".4f"),
                _ms(s["vs_original.d1_psnr"], ".2f"),
                _ms(s["vs_projected.corr_ref_to_test"], ".1f", 100),
                _ms(s["vs_projected.chamfer"], ".4f"),
                _ms(s["vs_projected.d1_psnr"], ".2f"),
            ]
        )
    L += _table(header, rows)
    L += ["", "## Quality vs original (`vs_original.*`)", ""] + _metric_table(summary, "vs_original", ssim)
    L += ["", "## Quality vs projected (`vs_projected.*`)", ""] + _metric_table(summary, "vs_projected", ssim)

    # Table III layout
    bw = bandwidth_rows(summary, n_scans)
    n_pts = statistics.mean(s["n_input"] for s in config.get("scans", [])) if n_scans else 0
    L += [
        "",
        "## Bandwidth (paper Table III layout)",
        "",
        f"A {RATE_HZ:g} Hz stream. Benchmarked sequence: {n_scans} scan(s) = {n_scans / RATE_HZ:g} s; "
        f"KITTI 00 extrapolation: {KITTI00_FRAMES} frames = {KITTI00_FRAMES / RATE_HZ:g} s at {RATE_HZ:g} Hz "
        "(the paper lists 470 s, the timestamp span). kB = 1000 B, MB = 10⁶ B. "
        "Paper (KITTI): original (downsampled) clouds 2,560 kB/s and 897 MB; bottleneck vectors 131 kB/s and 62 MB.",
        "",
    ]
    brow = [
        [
            "uncompressed xyz float32 (12 B/point)",
            _f(12 * n_pts / 1e3, ",.1f"),
            _f(12 * n_pts * RATE_HZ / 1e3, ",.0f"),
            _f(12 * n_pts * n_scans / 1e6, ",.2f"),
            _f(12 * n_pts * KITTI00_FRAMES / 1e6, ",.0f"),
        ]
    ]
    for b in bw:
        brow.append(
            [
                b["codec"],
                _f(b["kB_per_scan"], ",.1f"),
                _f(b["kB_per_s"], ",.0f"),
                _f(b["MB_benchmarked"], ",.2f"),
                _f(b["MB_kitti00"], ",.1f"),
            ]
        )
    L += _table(
        ["Codec", "kB/scan", f"kB/s @ {RATE_HZ:g} Hz", f"MB, {n_scans} scans", f"MB, KITTI 00 ({KITTI00_FRAMES} frames)"],
        brow,
    )

    # Table II layout
    L += [
        "",
        "## Table II layout (Downsampled / L_MSE / L_MSE + gradient), vs original, %",
        "",
    ]
    if not config.get("table2_variants"):
        L += [
            "RecNet model variants trained with and without the gradient loss are not available "
            "(recnet unavailable, or no `loss_variants()` hook in its codec module); only the Downsampled row is filled.",
            "",
        ]
    t2 = []
    for label, s in table2_rows(summary):
        paper = " / ".join(f"{v:.1f}" for v in PAPER_TABLE2[label])
        if s is None:
            t2.append([label, "–", "–", "–", "–", paper])
            continue
        t2.append(
            [
                label + (" (voxel 0.75 m)" if label == "Downsampled" else ""),
                _ms(s["vs_original.corr_ref_to_test"], ".1f", 100),
                _ms(s["vs_original.geom_sim"], ".1f", 100),
                _ms(s["vs_original.norm_sim"], ".1f", 100),
                _ms(s["vs_original.curv_sim"], ".1f", 100),
                paper,
            ]
        )
    L += _table(["Method", "Corr@0.5m", "GeomSim", "NormSim", "CurvSim", "paper (Corr/Geom/Norm/Curv)"], t2)
    notes = config.get("notes") or []
    if notes:
        L += ["", "## Notes", ""] + [f"- {n}" for n in notes]
    return "\n".join(L) + "\n"


# ----------------------------------------------------------------------------- plots
PLOTS = {
    "rd_chamfer.png": ("chamfer", "Chamfer distance [m]", True),
    "rd_d1_psnr.png": ("d1_psnr", "D1 PSNR [dB]", False),
    "rd_corr.png": ("corr_ref_to_test", "Corr@0.5m (ref→decoded) [%]", False),
}


def write_plots(summary: list[dict], out_dir: Path, note: Callable[[str], None]) -> list[str]:
    """Bytes per scan (log x) against Chamfer, D1 PSNR and Corr; one curve per family,
    left panel vs original, right panel vs projected. Non-finite values (lossless) are omitted."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except Exception as exc:
        note(f"plots skipped (matplotlib not available: {type(exc).__name__})")
        return []
    families: list[str] = []
    for s in summary:
        if s["family"] not in families:
            families.append(s["family"])
    written = []
    for fname, (metric, label, logy) in PLOTS.items():
        fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), sharey=True)
        for ax, ref in zip(axes, REFERENCES):
            for fi, fam in enumerate(families):
                pts = []
                for s in summary:
                    if s["family"] != fam:
                        continue
                    x, y = s["bytes"]["mean"], s[f"{ref}.{metric}"]["mean"]
                    if y is None or not math.isfinite(y) or (logy and y <= 0):
                        continue
                    pts.append((x, 100 * y if metric.startswith("corr") else y))
                if not pts:
                    continue
                pts.sort()
                xs, ys = zip(*pts)
                ax.plot(xs, ys, marker="os^vD<>ph*"[fi % 10], label=fam)
            ax.set_xscale("log")
            if logy:
                ax.set_yscale("log")
            ax.set_xlabel("bytes per scan")
            ax.set_title(ref.replace("_", " "))
            ax.grid(True, which="both", alpha=0.3)
        axes[0].set_ylabel(label)
        axes[1].legend(fontsize=8, loc="best")
        fig.tight_layout()
        path = out_dir / fname
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(str(path))
    return written


# ----------------------------------------------------------------------------- files
def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (float, np.floating)):
        f = float(o)
        if math.isnan(f):
            return "nan"
        if math.isinf(f):
            return "inf" if f > 0 else "-inf"
        return f
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    return o


def library_versions() -> dict:
    import importlib.metadata as md

    out = {"python": sys.version.split()[0]}
    for dist in ("reccodec", "numpy", "scipy", "open3d", "imagecodecs", "DracoPy", "zstandard", "torch"):
        try:
            out[dist] = md.version(dist)
        except Exception:
            out[dist] = None
    return out


def write_outputs(out_dir, records: list[dict], config: dict, note: Callable[[str], None]) -> dict:
    """Write results.json, results.md and the plots; returns {kind: path(s)}."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(records)
    doc = {"schema": SCHEMA, "version": SCHEMA_VERSION, "config": config, "records": records, "summary": summary}
    jpath = out / "results.json"
    jpath.write_text(json.dumps(_jsonable(doc), indent=1, allow_nan=False) + "\n", encoding="utf-8")
    mpath = out / "results.md"
    mpath.write_text(render_markdown(summary, config), encoding="utf-8")
    plots = write_plots(summary, out, note)
    return {"json": str(jpath), "markdown": str(mpath), "plots": plots}


def bench_config(sensor: Sensor, *, ssim: bool, tau: float, peak: float, repeats: int, codecs, scans, notes) -> dict:
    """The deterministic ``config`` block of results.json."""
    return {
        "sensor": sensor.to_dict(),
        "tau": float(tau),
        "peak": float(peak),
        "ssim": bool(ssim),
        "repeats": int(repeats),
        "threads": 1,
        "rate_hz": RATE_HZ,
        "kitti00_frames": KITTI00_FRAMES,
        "versions": library_versions(),
        "codecs": [{"codec": c.name, "family": c.family, "params": dict(c.params)} for c in codecs],
        "scans": scans,
        "table2_variants": any(c.family == "recnet-loss" for c in codecs),
        "notes": list(notes),
    }


def table2_note(codecs) -> str | None:
    """One-line note when the Table II RecNet variants are not benchmarked."""
    if any(c.family == "recnet-loss" for c in codecs):
        return None
    if recnet_loss_variants() is None:
        return "Table II: RecNet variants trained with and without the gradient loss are not available"
    return "Table II: RecNet loss variants were not selected (--codecs)"
