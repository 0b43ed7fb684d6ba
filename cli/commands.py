"""compress, decompress, info and test."""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass

import click

from reccodec.errors import one_line

from .common import (
    REC_SUFFIX,
    Run,
    atomic_write_bytes,
    check_target,
    expand_inputs,
    guard,
    human,
    read_input_bytes,
    write_stdout,
)

_verbosity = [
    click.option("-q", "--quiet", is_flag=True, help="Only print errors."),
    click.option("-v", "--verbose", count=True, help="Print more detail."),
]


def _common(fn):
    for opt in reversed(_verbosity):
        fn = opt(fn)
    return fn


def _level_flags(fn):
    """-1 … -9, as zstd's: the points codec's level (the same as --level N)."""
    for k in range(9, 0, -1):
        fn = click.option(f"-{k}", f"level_{k}", is_flag=True, hidden=k != 1,
                          help="-1 (fastest) … -9 (smallest): points level, as --level N." if k == 1 else None)(fn)
    return fn


def _merge_level_flags(kw: dict) -> None:
    picked = [k for k in range(1, 10) if kw.pop(f"level_{k}")]
    if len(picked) > 1 or (picked and kw.get("level") is not None and kw["level"] != picked[0]):
        raise click.UsageError("give one level: -1 … -9 or --level N")
    if picked:
        kw["level"] = picked[0]


# --------------------------------------------------------------------------- compress
@click.command("compress")
@click.argument("files", nargs=-1, required=True)
@click.option("--codec", default=None, help="Codec id: auto (default: points, unless an option only another codec "
              "takes is given), points (every point within --max-error, with intensity), range (error-bounded range "
              "image) or recnet (learned, a few kB, coarse; KITTI HDL-64E).")
@click.option("--sensor", default="auto", show_default=True,
              help="Sensor preset, or 'auto' to fit the laser table (ring field, firing order or elevations).")
@click.option("--max-error", type=float, default=None, help="range: max range error; points: max point error, Euclidean (metres, default 0.01).")
@click.option("--intensity-bits", type=int, default=None, help="points: keep intensity at N bits (lossy; default lossless).")
@click.option("--no-intensity", is_flag=True, help="points: leave intensity out.")
@click.option("--level", type=int, default=None, help="points: 1 (fastest) .. 9 (smallest), default 5; range: coder "
              "effort 0..9 (default 3); recnet --latent-bits: zstd level 1..22.")
@click.option("--latent-bits", type=click.Choice(["16", "8", "6", "4"]), default=None, help="recnet: pack the latent as float16 or per-channel integers + zstd instead of the prior.")
@click.option("--rate", type=click.Choice(["1", "2", "3", "4", "5"]), default=None, help="recnet: latent prior rate, 1 (smallest) to 5 (default 3).")
@click.option("--model", "model_id", default=None, metavar="ID",
              help="recnet: this model (shipped, or in a folder on $RECCODEC_MODEL_PATH) instead of the one that fits the sensor.")
@click.option("--no-latent", is_flag=True, help="Do not embed the place-recognition descriptors (latent and place code): smaller files.")
@click.option("--format", "fmt", default=None, help="Input point format (overrides the suffix).")
@click.option("-o", "--output", default=None, help="Output file (single input only; FILE.rec with -r DIR: an archive).")
@click.option("-c", "--stdout", "to_stdout", is_flag=True, help="Write to standard output.")
@click.option("-f", "--force", is_flag=True, help="Overwrite existing outputs.")
@click.option("-k", "--keep", is_flag=True, default=False, help="Keep the source (the default; conflicts with --rm).")
@click.option("--rm", "remove", is_flag=True, help="Delete the source after a verified write.")
@click.option("-r", "--recursive", is_flag=True, help="Recurse into directories.")
@click.option("--archive", "as_archive", is_flag=True, help="Pack several input files into one archive (-o FILE.rec).")
@click.option("--poses", default=None, help="Archive: KITTI poses file (overrides a KITTI layout's own poses).")
@click.option("--calib", default=None, help="Archive: calib.txt with Tr for --poses ('identity': poses are sensor poses).")
@click.option("-T", "--threads", type=int, default=1, show_default=True,
              help="Archive: worker processes (0: all cores); one file: threads for one cloud (the same bytes for any -T).")
@click.option("--engine", type=click.Choice(["local", "dask"]), default="local", show_default=True, help="Archive: process pool or Dask cluster.")
@click.option("--scheduler", default=None, help="Archive, --engine dask: scheduler address (default: a LocalCluster).")
@click.option("--resume", is_flag=True, help="Archive: continue the partial OUTPUT.part of an interrupted run.")
@click.option("--topic", default=None, help="Bag: the PointCloud2 topic (needed when the bag has several; bag to bag: only this one, default all).")
@click.option("--pose-topic", default=None, help="Bag: poses from this nav_msgs/Odometry, PoseStamped, PoseWithCovarianceStamped or tf topic.")
@click.option("--frames", "tf_frames", default=None, help="Bag: the tf transform to use as pose, parent:child (topic /tf by default).")
@_level_flags
@_common
def compress_cmd(files, quiet, verbose, **kw):
    """Compress point files (.bin .pcd .ply .npy .las) into .rec files.

    The default codec (auto) is points: every point back within --max-error (1 cm), with its
    intensity. With -r DIR -o FILE.rec (or --archive and several files -o FILE.rec), writes one
    archive. A ROS bag (.mcap, .db3, .bag, or a ROS 2 bag directory) becomes one archive of its
    PointCloud2 messages, each frame keeping its stamp and frame_id; with -o OUT.mcap, .db3 or .bag
    it becomes a bag whose PointCloud2 messages are CompressedPointCloud2, the rest copied.
    """
    from reccodec.formats import format_for_path

    run = Run(quiet, verbose)
    _merge_level_flags(kw)
    opts = compress_options(kw)
    job = CompressJob(**kw)
    if job.keep and job.remove:
        raise click.UsageError("-k/--keep and --rm contradict each other")

    def wanted(p: str) -> bool:
        if p.endswith(REC_SUFFIX):
            return False
        try:
            format_for_path(p, job.fmt)
            return True
        except Exception:
            return False

    from .bag_cmd import compress_bag, looks_like_bag

    bags = [p for p in files if looks_like_bag(p)]
    if bags:
        if len(files) > 1:
            raise click.UsageError("a bag is compressed on its own: one bag per command")
        from .bag_cmd import compress_bag_to_bag, wants_bag_output

        if job.output and wants_bag_output(job.output, None):
            if job.to_stdout or job.remove or job.as_archive or job.poses or job.calib or job.pose_topic \
                    or job.tf_frames or job.resume or job.scheduler or job.engine != "local" or job.threads != 1:
                raise click.UsageError("bag to bag takes --topic, codec options and -f (no -c, --rm, --archive, --poses, "
                                       "--calib, --pose-topic, --frames, --resume, -T, --engine, --scheduler)")
            guard(run, files[0], compress_bag_to_bag, run, files[0], opts, job)
            run.exit()
        if job.output and not job.output.endswith(REC_SUFFIX) or job.to_stdout or job.remove or job.as_archive \
                or job.poses or job.calib:
            raise click.UsageError("a bag is written as one archive with -o FILE.rec (no -c, --rm, --archive, --poses, --calib)")
        _check_engine(job)
        guard(run, files[0], compress_bag, run, files[0], opts, job)
        run.exit()
    if job.topic or job.pose_topic or job.tf_frames:
        raise click.UsageError("--topic, --pose-topic and --frames read ROS bags: give a .mcap, .db3, .bag or bag directory")
    archive_mode = bool(job.output) and job.output.endswith(REC_SUFFIX) and (
        job.as_archive or any(p != "-" and os.path.isdir(p) for p in files))
    if archive_mode:
        if job.to_stdout or job.remove:
            raise click.UsageError("archives are written with -o FILE.rec only (no -c, no --rm)")
        _check_engine(job)
        from .archive_cmd import compress_archive

        guard(run, job.output, compress_archive, run, files, opts, job, wanted)
        run.exit()
    if job.as_archive or job.poses or job.calib or job.resume or job.scheduler or job.engine != "local":
        raise click.UsageError("--archive, --poses, --calib, --engine, --scheduler and --resume make an archive: "
                               "give -o FILE.rec and a directory (-r) or --archive")
    if job.threads < 0:
        raise click.UsageError("-T/--threads must be >= 0")
    from reccodec.threads import set_codec_threads

    set_codec_threads(job.threads or os.cpu_count() or 1)
    inputs = expand_inputs(files, job.recursive, wanted, run)
    if (job.output or job.to_stdout) and len(inputs) > 1:
        raise click.UsageError("-o/--output and -c/--stdout take a single input file (--archive packs them into one .rec)")
    if job.output and job.to_stdout:
        raise click.UsageError("-o and -c are mutually exclusive")
    for path in inputs:
        guard(run, path, _compress_one, run, path, opts, job)
    run.exit()


@dataclass
class CompressJob:
    """Where ``compress`` reads and writes (everything but the codec options)."""

    fmt: str | None = None
    output: str | None = None
    to_stdout: bool = False
    force: bool = False
    keep: bool = False
    remove: bool = False
    recursive: bool = False
    as_archive: bool = False
    poses: str | None = None
    calib: str | None = None
    threads: int = 1
    engine: str = "local"
    scheduler: str | None = None
    resume: bool = False
    topic: str | None = None
    pose_topic: str | None = None
    tf_frames: str | None = None


_OPTION_KEYS = ("codec", "sensor", "max_error", "intensity_bits", "no_intensity", "level", "latent_bits", "rate",
                "model_id", "no_latent")


def compress_options(kw: dict):
    """The :class:`~reccodec.api.CompressOptions` of the compress command's flags (taken out of ``kw``)."""
    from reccodec.api import CompressOptions

    o = {k: kw.pop(k) for k in _OPTION_KEYS}
    return CompressOptions(codec=o["codec"] or "auto", sensor=o["sensor"], max_error=o["max_error"],
                           level=o["level"], rate=int(o["rate"]) if o["rate"] else None,
                           latent_bits=int(o["latent_bits"]) if o["latent_bits"] else None, model=o["model_id"],
                           intensity_bits=o["intensity_bits"], no_intensity=bool(o["no_intensity"]),
                           latent=not o["no_latent"])


def _check_engine(job: CompressJob) -> None:
    if job.scheduler and job.engine != "dask":
        raise click.UsageError("--scheduler needs --engine dask")
    if job.threads < 0:
        raise click.UsageError("-T/--threads must be >= 0")


def _compress_one(run, path, opts, job: CompressJob):
    from reccodec.api import encode_frame
    from reccodec.errors import RecError
    from reccodec.formats import format_for_path, read_points

    fmt, output, to_stdout, force, remove = job.fmt, job.output, job.to_stdout, job.force, job.remove
    if path.endswith(REC_SUFFIX) and fmt is None:
        raise RecError(f"{path}: already a .rec file")
    if path == "-" and fmt is None:
        raise RecError("reading points from stdin needs --format")
    if path == "-" and not (output or to_stdout):
        raise RecError("stdin input needs -o FILE or -c")
    target = None if to_stdout else (output or _rec_name(path))
    if target is not None:
        check_target(target, force, source=path)
    fmt_name = format_for_path(path if path != "-" else "stdin", fmt)
    if path == "-":
        cloud = _read_stdin_points(fmt_name)
        src_bytes = None
    else:
        if not os.path.exists(path):
            raise RecError(f"{path}: no such file")
        cloud = read_points(path, fmt)
        src_bytes = os.path.getsize(path)
    if cloud.ignored:
        run.info(f"{path}: field{'s' if len(cloud.ignored) > 1 else ''} {', '.join(cloud.ignored)} not kept "
                 "(reccodec reads x, y, z, intensity and ring)")
    source = {"format": fmt_name, "name": os.path.basename(path), "intensity": cloud.intensity is not None}
    if path != "-":
        source["suffix"] = os.path.splitext(path)[1].lower()
    if src_bytes is not None:
        source["bytes"] = int(src_bytes)
    data, res = encode_frame(cloud, opts, source=source)
    st = res.stats
    if isinstance(opts.sensor, str) and opts.sensor.strip().lower() == "auto" and len(cloud):
        run.info(f"{path}: sensor auto -> {res.sensor.summary()} ({res.sensor.description})")
    if res.choice is not None:
        run.info(f"{path}: codec auto -> {res.header['codec']} ({res.choice})")
    if st.nonfinite:
        run.warn(f"{path}: dropped {human(st.nonfinite)} non-finite (NaN/inf) points")
    if len(cloud) == 0 or st.input == st.nonfinite:
        run.warn(f"{path}: empty cloud; writing an empty .rec")
    if remove:
        _check_removable(path, res.header, cloud.intensity is not None)
    if target is None:
        write_stdout(data, force)
    else:
        atomic_write_bytes(target, data, force)
        if remove:
            _verify_written(target, data)
            os.unlink(path)
    size = len(data)
    ratio = f"{src_bytes / size:.1f}x, " if src_bytes else ""
    run.info(
        f"{path}: {human(src_bytes) + ' -> ' if src_bytes else ''}{human(size)} bytes ({ratio}{res.header['codec']})"
        f" -> {target or 'stdout'}"
    )
    run.detail(
        f"  {human(st.kept)} of {human(st.input)} points kept as pixels; dropped: {st.out_of_fov} outside FOV, "
        f"{st.zero_range} at zero range, {st.nonfinite} non-finite, {st.beyond_max_range} beyond max range; "
        f"{human(st.occluded)} merged into nearer points"
    )


def _check_removable(path: str, header: dict, has_intensity: bool) -> None:
    """--rm deletes a source only when its .rec gives every point back (within --max-error) with
    its intensity: the ``points`` codec, intensity lossless. Nothing is written otherwise."""
    from reccodec.errors import RecError

    codec, params = header.get("codec"), header.get("codec_params") or {}
    why = None
    if codec != "points":
        why = f"{codec} does not give every point back (--codec points does)"
    elif has_intensity and not params.get("intensity"):
        why = "the intensity is left out"
    elif has_intensity and params.get("intensity_bits") is not None:
        why = "the intensity is kept lossily (--intensity-bits)"
    if why:
        raise RecError(f"{path}: --rm would lose data: {why}; nothing written, source kept")


def _rec_name(path: str) -> str:
    root, _ = os.path.splitext(path)
    return root + REC_SUFFIX


def _read_stdin_points(fmt_name: str):
    from reccodec.formats import read_points

    data = read_input_bytes("-")
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "stdin." + fmt_name)
        with open(p, "wb") as f:
            f.write(data)
        return read_points(p, fmt_name)


def _verify_written(target: str, data: bytes) -> None:
    from reccodec import api
    from reccodec.errors import RecError

    with open(target, "rb") as f:
        back = f.read()
    if back != data:
        raise RecError(f"{target}: verification failed; source kept")
    api.decompress(back)


# --------------------------------------------------------------------------- decompress
@click.command("decompress")
@click.argument("files", nargs=-1, required=True)
@click.option("-o", "--output", default=None, help="Output file; its suffix picks the format (single input only). "
              "Archives: a directory, or the map file with --merge.")
@click.option("--format", "fmt", default=None, help="Output point format (overrides the suffix).")
@click.option("-c", "--stdout", "to_stdout", is_flag=True, help="Write to standard output.")
@click.option("-f", "--force", is_flag=True, help="Overwrite existing outputs.")
@click.option("--rm", "remove", is_flag=True, help="Delete the .rec after a successful write.")
@click.option("-r", "--recursive", is_flag=True, help="Recurse into directories.")
@click.option("--frames", default=None, help="Archive: frames to extract, python slice syntax (100:200, ::10, -5:, 7).")
@click.option("--merge", is_flag=True, help="Archive: move every frame by its pose into one map (-o MAP.pcd).")
@click.option("--voxel", type=float, default=None, help="--merge: voxel size in metres for downsampling.")
@click.option("--poses", default=None, help="--merge: KITTI poses file instead of the archive's poses.")
@click.option("--calib", default=None, help="--merge: calib.txt with Tr for --poses ('identity': sensor poses).")
@click.option("--topic", default=None, help="Bag output: topic for every message (default: each frame's own); bag to bag: the one topic to decompress.")
@_common
def decompress_cmd(files, output, fmt, to_stdout, force, remove, recursive, frames, merge, voxel, poses, calib, topic, quiet, verbose):
    """Decompress .rec files back to point files (the original format by default).

    An archive extracts to a directory (-o DIR, default: its name without .rec), or with
    --merge to one world map. -o OUT.mcap, OUT.db3 or OUT.bag (or --format rosbag2 -o DIR)
    writes the frames as PointCloud2 messages with their stamps, topic and frame_id. A bag of
    CompressedPointCloud2 (compress BAG -o SMALL.mcap) gives its PointCloud2 messages back.
    """
    run = Run(quiet, verbose)
    from .bag_cmd import decompress_bag, wants_bag_output

    if wants_bag_output(output, fmt):
        if len(files) != 1 or to_stdout or remove or merge or recursive:
            raise click.UsageError("bag output takes one .rec and -o OUT (no -c, --rm, --merge, -r)")
        from .bag_cmd import decompress_bag_to_bag, looks_like_bag

        if looks_like_bag(files[0]):
            if frames is not None or (fmt is not None and fmt.strip().lower() == "rosbag2"):
                raise click.UsageError("bag to bag takes -o OUT.mcap, .db3 or .bag, --topic and -f (no --frames, --format)")
            guard(run, files[0], decompress_bag_to_bag, run, files[0], output, force, topic)
            run.exit()
        guard(run, files[0], decompress_bag, run, files[0], output, fmt, force, frames, topic)
        run.exit()
    if topic:
        raise click.UsageError("--topic goes with bag output (-o OUT.mcap, .db3 or .bag)")
    if (voxel is not None or poses or calib) and not merge:
        raise click.UsageError("--voxel, --poses and --calib go with --merge")
    inputs = expand_inputs(files, recursive, lambda p: p.endswith(REC_SUFFIX), run)
    if (output or to_stdout) and len(inputs) > 1:
        raise click.UsageError("-o/--output and -c/--stdout take a single input file")
    from .archive_cmd import decompress_archive, looks_like_archive

    for path in inputs:
        if frames is not None or merge or looks_like_archive(path):
            if to_stdout or remove:
                raise click.UsageError("archives decompress to files (-o), without -c or --rm")
            guard(run, path, decompress_archive, run, path, output, fmt, force, frames, merge, voxel, poses, calib)
        else:
            guard(run, path, _decompress_one, run, path, output, fmt, to_stdout, force, remove)
    run.exit()


def _decompress_one(run, path, output, fmt, to_stdout, force, remove):
    from reccodec import api
    from reccodec.errors import RecError
    from reccodec.formats import PointCloud, format_for_path, write_points

    data = read_input_bytes(path)
    cloud = api.decompress(data)
    header = cloud.header
    points = cloud.xyz
    src = header.get("source") if isinstance(header.get("source"), dict) else {}
    if to_stdout:
        out_fmt = fmt or str(src.get("format") or "bin")
        format_for_path("x", out_fmt)
    else:
        if output is None:
            if path == "-":
                raise RecError("stdin input needs -o FILE or -c")
            output = _restored_name(path, src, fmt)
        out_fmt = format_for_path(output, fmt)
        check_target(output, force, source=path)
    cloud = PointCloud(points, cloud.intensity)
    if to_stdout:
        with tempfile.TemporaryDirectory() as d:
            tmp = os.path.join(d, "out." + out_fmt)
            write_points(tmp, cloud, out_fmt)
            with open(tmp, "rb") as f:
                write_stdout(f.read(), force)
    else:
        write_points(output, cloud, out_fmt)
        if remove:
            os.unlink(path)
    run.info(f"{path}: {human(len(points))} points ({header['codec']}) -> {output or 'stdout'}")


def _restored_name(path: str, src: dict, fmt: str | None) -> str:
    from reccodec.formats import FORMATS

    root = path[: -len(REC_SUFFIX)] if path.endswith(REC_SUFFIX) else path
    suffix = src.get("suffix")
    if fmt is not None:
        suffix = FORMATS[fmt].suffixes[0] if fmt in FORMATS else "." + fmt
    if not isinstance(suffix, str) or not suffix.startswith(".") or "/" in suffix:
        suffix = ".bin"
    out = root + suffix
    if out == path:
        out = root + ".out" + suffix
    return out


# --------------------------------------------------------------------------- info / test
def _describe(path: str) -> dict:
    """Header summary and checksum status of every frame (payloads verified, not decoded)."""
    from reccodec.container import RecFile
    from reccodec.container.archive import kept_points
    from reccodec.errors import ChecksumError

    with RecFile.open(path) as rf:
        frames = []
        for i, fi in enumerate(rf.frames):
            try:
                rf.read_frame(i)
                status = "ok"
            except ChecksumError:
                status = "bad"
            frames.append((fi, status))
        size, archive = rf.size, rf.archive
    fi, status = frames[0]
    h = fi.header
    sensor = h["sensor"]
    src = h.get("source") if isinstance(h.get("source"), dict) else {}
    out = {
        "file": path,
        "version": f"{fi.version[0]}.{fi.version[1]}",
        "flags": fi.flags,
        "codec": h["codec"],
        "codec_params": h.get("codec_params", {}),
        "sensor": {k: sensor.get(k) for k in ("name", "fov_up", "fov_down", "height", "width", "max_range")}
        | ({"projection": sensor["projection"]} if "projection" in sensor else {}),
        "points": h["points"],
        "projected_points": kept_points(h),
        "stats": h.get("stats", {}),
        "source": src,
        "model": h.get("model"),
        "latent": _latent_summary(h.get("latent")),
        "place": _latent_summary(h.get("place")),
        "meta": h.get("meta", {}),
        "header_bytes": fi.header_length,
        "payload_bytes": fi.payload_length,
        "file_bytes": size,
        "frames": len(frames),
        "archive": archive,
        "checksum": "ok" if all(s == "ok" for _, s in frames) else "bad",
    }
    if len(frames) > 1:  # an archive: totals over its frames (the rest describes frame 0)
        hs = [f.header for f, _ in frames]
        out["points"] = sum(int(x.get("points") or 0) for x in hs)
        kept = [kept_points(x) for x in hs]
        out["projected_points"] = sum(kept) if all(isinstance(k, int) for k in kept) else None
        srcs = [x.get("source") if isinstance(x.get("source"), dict) else {} for x in hs]
        src_bytes = [x.get("bytes") for x in srcs]
        src = {"bytes": sum(src_bytes)} if all(isinstance(b, int) and b > 0 for b in src_bytes) else {}
        out["source_bytes"] = src.get("bytes")
    if src.get("bytes"):
        out["ratio"] = round(src["bytes"] / size, 3)
    if archive:
        out["bad_frames"] = [i for i, (_, s) in enumerate(frames) if s != "ok"]
    return out


def _latent_summary(lat) -> dict | None:
    if not isinstance(lat, dict):
        return None
    data = lat.get("data")
    return {k: v for k, v in lat.items() if k != "data"} | {"bytes": len(data) if isinstance(data, bytes) else 0}


def _short(obj):
    """Human view: binary blobs as their size."""
    if isinstance(obj, dict):
        return {str(k): _short(v) for k, v in obj.items()}
    if isinstance(obj, bytes):
        return f"<{len(obj)} bytes>"
    return obj


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, bytes):
        return obj.hex()
    return obj


@click.command("info")
@click.argument("files", nargs=-1, required=True)
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@_common
def info_cmd(files, as_json, quiet, verbose):
    """Show header, sizes, ratio and checksum status."""
    run = Run(quiet, verbose)
    records = []

    def one(path):
        d = _describe(path)
        records.append(d)
        if d["checksum"] != "ok":
            run.error(f"{path}: checksum mismatch")
        if not as_json:
            _print_info(d)

    for path in files:
        guard(run, path, one, path)
    if as_json:
        click.echo(json.dumps(_jsonable(records[0] if len(files) == 1 and records else records), indent=2))
    run.exit()


def _print_info(d: dict) -> None:
    s = d["sensor"]
    lines = [
        f"{d['file']}",
        f"  format      .rec v{d['version']}{' archive, %d frames' % d['frames'] if d['archive'] else ''}",
        f"  codec       {d['codec']} {json.dumps(_short(d['codec_params']))}",
        f"  sensor      {s['name']}: {s['fov_up']:+g}/{s['fov_down']:+g} deg, {s['height']}x{s['width']}"
        + (" (a row per laser)" if s.get("projection") == "lasers" else ""),
        f"  points      {human(d['points'])} in over {d['frames']} frames" + (
            f", {human(d['projected_points'])} kept as range-image pixels" if d["projected_points"] and d["codec"] != "points" else "")
        if d["frames"] > 1 else
        f"  points      {human(d['points'])} in, " + (
            (f"{human(d['points'])} back (small stream: the cloud's distinct cells)" if d["codec_params"].get("small") else
             f"{human(sum(int(d['codec_params'].get(k, 0)) for k in ('ring_coded', 'fallback', 'raw')))} back "
             f"({human(d['codec_params'].get('ring_coded', 0))} ring-coded, "
             f"{human(d['codec_params'].get('fallback', 0))} grid, {human(d['codec_params'].get('raw', 0))} raw)")
            if d["codec"] == "points" else f"{human(d['projected_points'] or 0)} kept as range-image pixels"),
        f"  sizes       header {human(d['header_bytes'])} B, payload {human(d['payload_bytes'])} B, "
        f"file {human(d['file_bytes'])} B" + (f", ratio {d['ratio']:.2f}x" if d.get("ratio") else ""),
        f"  source      {d['source'].get('name', '?')} ({d['source'].get('format', '?')})" if d["frames"] == 1 else
        f"  source      {human(d['source_bytes']) + ' B in all frames' if d.get('source_bytes') else '?'}",
        f"  model       {d['model']['id'] if d['model'] else '-'}",
        f"  latent      {'yes' if d['latent'] else 'no'}",
        f"  place code  " + (f"{d['place'].get('kind')}, {d['place']['bytes']} B" if d["place"] else "no"),
        f"  checksum    {d['checksum']}",
    ]
    click.echo("\n".join(lines))


@click.command("test")
@click.argument("files", nargs=-1, required=True)
@_common
def test_cmd(files, quiet, verbose):
    """Fully decode .rec files and check their integrity; writes nothing."""
    run = Run(quiet, verbose)

    def one(path):
        from reccodec.api import decompress
        from reccodec.container import RecFile
        from reccodec.errors import RecError

        from .archive_cmd import looks_like_archive, test_archive

        if looks_like_archive(path):
            return test_archive(run, path)
        with RecFile.open(path) as rf:
            bad = []
            n = 0
            for i in range(len(rf)):
                try:
                    n += len(decompress(rf.read_frame(i)))
                except RecError as exc:
                    bad.append(i)
                    run.error(f"{path}: frame {i}: {one_line(exc)}")
            if not bad:
                run.info(f"{path}: OK ({len(rf)} frame{'s' if len(rf) != 1 else ''}, {human(n)} points)")

    for path in files:
        guard(run, path, one, path)
    run.exit()
