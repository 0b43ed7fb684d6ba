"""ROS bags on the command line: ``compress BAG -o X.rec``, ``decompress X.rec -o OUT.mcap|.db3|.bag``, and bag to bag
(``compress BAG -o SMALL.mcap``, ``decompress SMALL.mcap -o FULL.mcap``)."""

from __future__ import annotations

import os

from .common import REC_SUFFIX, Run, human

BAG_OUT_SUFFIXES = (".mcap", ".db3", ".bag")


def looks_like_bag(path: str) -> bool:
    from reccodec.formats.bag import is_bag

    return path != "-" and is_bag(path)


def wants_bag_output(output: str | None, fmt: str | None) -> bool:
    if fmt is not None and fmt.strip().lower() in ("rosbag2", "mcap", "db3", "bag", "rosbag"):
        return True
    return bool(output) and os.path.splitext(output)[1].lower() in BAG_OUT_SUFFIXES


def _size(path: str) -> int:
    if os.path.isdir(path):
        return sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(path) for f in fs)
    return os.path.getsize(path)


def compress_bag(run: Run, path, opts, job) -> None:
    """One bag topic -> one archive; every frame keeps its stamp (ns) and frame_id."""
    from reccodec import batch
    from reccodec.batch.bags import bag_items
    from reccodec.errors import RecError
    from reccodec.sensor import Sensor

    output, codec, sensor, force = job.output, opts.codec, opts.sensor, job.force
    topic, pose_topic, frames, threads, engine, scheduler, resume = (job.topic, job.pose_topic, job.tf_frames, job.threads,
                                                                    job.engine, job.scheduler, job.resume)
    if not output:
        stem = path.rstrip("/") if os.path.isdir(path) else os.path.splitext(path)[0]
        output = stem + REC_SUFFIX
    if os.path.abspath(output) == os.path.abspath(path):
        raise RecError(f"{output}: would overwrite the bag")
    if os.path.lexists(output) and not force:
        raise RecError(f"{output}: already exists; use -f to overwrite")
    info, items = bag_items(path, topic, pose_topic, frames)
    if not info.count:
        raise RecError(f"{path}: topic {info.topic} has no messages; nothing written")
    cfg = batch.EncodeConfig.from_options(opts)
    cfg.sensor, items = batch.peek_sensor(items, cfg)
    if isinstance(sensor, str) and sensor.strip().lower() == "auto":
        run.info(f"{output}: sensor auto -> {Sensor.from_dict(cfg.sensor).summary()} (from the first scan; checked on every frame, refitted where its rings disagree)")
    if str(codec).strip().lower() == "auto":
        from reccodec.api import choose_codec

        cfg.codec, why = choose_codec(Sensor.from_dict(cfg.sensor), **cfg.options)
        codec = cfg.codec
        run.info(f"{output}: codec auto -> {cfg.codec} ({why})")
    run.detail(f"{output}: {info.count} messages on {info.topic}, engine {engine}, -T {threads}")
    try:
        res = batch.create_archive(items, output, cfg, threads=threads, engine=engine, scheduler=scheduler,
                                   resume=resume, force=force, meta=info.meta(), total=info.count,
                                   progress=run.progress, report=run)
    except KeyboardInterrupt:
        part = output + batch.PART_SUFFIX
        kept = f"; partial archive kept in {part} (--resume continues it)" if os.path.exists(part) else ""
        run.error(f"{output}: interrupted{kept}")
        raise SystemExit(130)
    src = _size(path)
    rate = (res.frames - res.resumed) / res.seconds if res.seconds > 0 else 0.0
    resumed = f", {res.resumed} resumed" if res.resumed else ""
    run.info(f"{output}: {res.frames} frames from {info.topic}{resumed}, {human(src)} -> {human(res.bytes)} bytes "
             f"({src / res.bytes:.1f}x), {codec}, {rate:.1f} scans/s")
    if info.pose_report():
        run.info(f"{output}: {info.pose_report()}")
    if res.failed:
        run.error(f"{output}: {len(res.failed)} message(s) left out (see above)")


def _stamp(meta: dict, i: int) -> int:
    s = meta.get("stamp_ns")
    if isinstance(s, int) and not isinstance(s, bool):
        return s
    t = meta.get("timestamp")
    if isinstance(t, (int, float)) and not isinstance(t, bool):
        return int(round(float(t) * 1e9))
    return i * 100_000_000  # no time recorded: 10 Hz from zero


def decompress_bag(run: Run, path, output, fmt, force, frames, topic) -> None:
    """Frames of a `.rec` -> PointCloud2 messages with their stamps, topic and frame_id."""
    import numpy as np

    from reccodec.api import decompress
    from reccodec.batch import parse_frames
    from reccodec.container import RecFile
    from reccodec.errors import RecError, one_line
    from reccodec.formats.bag import BagWriter

    directory = fmt is not None and fmt.strip().lower() == "rosbag2"
    if not output:
        raise RecError("bag output needs -o OUT.mcap, OUT.db3, OUT.bag (or --format rosbag2 -o DIR)")
    bad: list[int] = []
    no_intensity = 0
    with RecFile.open(path, recover=True) as ar:
        if ar.problem:
            run.error(f"{path}: {ar.problem}; {len(ar)} frames recovered by walking the file")
        sel = parse_frames(frames, len(ar))
        with BagWriter(output, directory=directory, force=force) as w:
            for i in sel:
                try:
                    frame = ar.read_frame(i)
                    cloud = decompress(frame)
                except RecError as exc:
                    bad.append(i)
                    run.error(f"{path}: frame {i}: {one_line(exc)}")
                    continue
                meta = frame.header.get("meta") if isinstance(frame.header.get("meta"), dict) else {}
                inten = cloud.intensity
                if inten is None:
                    no_intensity += 1
                    inten = np.zeros(len(cloud), np.float32)
                w.add(topic or str(meta.get("topic") or "/points"), _stamp(meta, i), str(meta.get("frame_id") or "lidar"),
                      cloud.xyz, inten, cloud.attrs.get("ring"),
                      log_ns=meta["log_ns"] if isinstance(meta.get("log_ns"), int) else None)
            if not w.count:
                raise RecError(f"{path}: no frame could be decoded; nothing written")
    note = f"; intensity not kept by the codec in {no_intensity}, written as 0" if no_intensity else ""
    run.info(f"{path}: {w.count} frame(s) -> {output} (PointCloud2){note}"
             + (f" ({len(bad)} bad frame(s) skipped)" if bad else ""))


def compress_bag_to_bag(run: Run, path, opts, job) -> None:
    """A bag -> a bag of the same ROS version: PointCloud2 topics as CompressedPointCloud2, the rest copied."""
    import time

    from reccodec.formats.bagconvert import compress_bag_to_bag as convert

    t0 = time.perf_counter()
    rep = convert(path, job.output, opts, topic=job.topic, force=job.force)
    dt = time.perf_counter() - t0
    src, out = _size(path), _size(job.output)
    rate = rep.converted / dt if dt > 0 else 0.0
    run.info(f"{job.output}: {rep.converted} PointCloud2 message(s) on {', '.join(rep.topics)} -> CompressedPointCloud2 "
             f"({', '.join(sorted(rep.codecs)) or '-'}), {human(rep.bytes_in)} -> {human(rep.bytes_out)} bytes"
             + (f" ({rep.bytes_in / rep.bytes_out:.1f}x)" if rep.bytes_out else "")
             + f"; {rep.copied} other message(s) copied; bag {human(src)} -> {human(out)} bytes, {rate:.1f} scans/s")


def decompress_bag_to_bag(run: Run, path, output, force, topic) -> None:
    """A bag of CompressedPointCloud2 (reccodec format) -> PointCloud2 again, the rest copied."""
    from reccodec.formats.bagconvert import decompress_bag_to_bag as convert

    rep = convert(path, output, topic=topic, force=force)
    run.info(f"{output}: {rep.converted} CompressedPointCloud2 message(s) on {', '.join(rep.topics)} -> PointCloud2; "
             f"{rep.copied} other message(s) copied; bag {human(_size(path))} -> {human(_size(output))} bytes")
