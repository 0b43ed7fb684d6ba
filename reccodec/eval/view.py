"""Pictures of `.rec` files (``reccodec view``): a frame's range image and bird's-eye view, an
archive's merged map with its trajectory and loop closures.

Drawn with matplotlib's Agg canvas (no display, no pyplot state); matplotlib is imported inside
the functions so ``import reccodec`` stays light. :func:`view_frame` and :func:`view_archive`
return a ``matplotlib.figure.Figure``; :func:`png_bytes` renders one.
"""

from __future__ import annotations

import math
import time

import numpy as np

__all__ = ["view_frame", "view_archive", "png_bytes", "EXTENT_M", "DPI"]

EXTENT_M = 60.0  # bird's-eye views reach ±60 m around the sensor (or around the trajectory)
DPI = 100
FALLBACK_SENSOR = "kitti-hdl64"  # the projection of a frame whose header names no sensor
BEV_CELLS = 600  # raster cells across a frame's bird's-eye view (0.2 m at ±60 m)
MAP_CELLS = 900  # raster cells along the longer side of an archive's map
MAP_FRAMES = 12  # frames decoded for an archive's map at most (every k-th one beyond that)
LOOP_QUERIES = 6  # frames searched for loop closures at most (every k-th one)
AGREE_M = 5.0  # a loop whose poses lie within this many metres is drawn as confirmed


# --------------------------------------------------------------------------- rendering
def png_bytes(fig, dpi: int = DPI) -> bytes:
    """The figure as PNG bytes (Agg, no display)."""
    import io

    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": None})
    return buf.getvalue()


def _figure(w: float, h: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _cmap(name: str, bad: str):
    import matplotlib

    return matplotlib.colormaps[name].with_extremes(bad=bad)


def _raster(xy: np.ndarray, values: np.ndarray | None, lo: np.ndarray, cell: float, shape: tuple[int, int],
            how: str) -> np.ndarray:
    """Points (N×2) binned into an H×W grid from corner ``lo``: the ``mean`` or ``max`` of
    ``values`` per cell, or the ``count``; NaN where a cell holds no point."""
    h, w = shape
    ij = np.floor((xy - lo) / cell).astype(np.int64)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
    pix = ij[ok, 1] * w + ij[ok, 0]
    n = np.bincount(pix, minlength=h * w).astype(np.float64)
    if how == "count":
        out = n
    elif how == "mean":
        out = np.bincount(pix, weights=values[ok].astype(np.float64), minlength=h * w) / np.maximum(n, 1)
    else:
        out = np.full(h * w, -np.inf)
        np.maximum.at(out, pix, values[ok].astype(np.float64))
    out = out.astype(np.float32)
    out[n == 0] = np.nan
    return out.reshape(h, w)


def _limits(v: np.ndarray, lo_pct: float = 1.0, hi_pct: float = 99.0) -> tuple[float, float]:
    v = v[np.isfinite(v)]
    if not len(v):
        return 0.0, 1.0
    a, b = (float(x) for x in np.percentile(v, [lo_pct, hi_pct]))
    return (a, b) if b > a else (a, a + 1.0)


# --------------------------------------------------------------------------- one frame
def _sensor_of(cloud):
    from ..sensor import Sensor
    from ..sensor.estimate import get_sensor

    s = cloud.sensor
    if isinstance(s, Sensor):
        return s, False
    return get_sensor(FALLBACK_SENSOR), True


def _describe(cloud, nbytes: int | None, sensor, fallback: bool) -> str:
    n = len(cloud)
    parts = [f"codec {cloud.codec or '?'}",
             f"sensor {sensor.summary()}" + (" (preset: the frame names none)" if fallback else ""),
             f"{n:,} points"]
    if nbytes is not None:
        parts.append(f"{nbytes:,} bytes" + (f" ({8 * nbytes / n:.2f} bits/point)" if n else ""))
    return " · ".join(parts)


def _range_panel(fig, ax, cloud, sensor) -> None:
    from ..projection import project

    img = project(cloud.xyz, sensor)
    r = np.where(img.mask, img.range, np.nan)
    lo, hi = _limits(r, 0.5, 99.5)
    h, w = r.shape
    if sensor.laser_rows:
        extent, ylabel = (180, -180, h - 0.5, -0.5), "row (one per laser, top laser first)"
    else:
        extent, ylabel = (180, -180, sensor.fov_down, sensor.fov_up), "elevation (deg)"
    im = ax.imshow(r, cmap=_cmap("turbo", "#202020"), vmin=lo, vmax=hi, aspect="auto", extent=extent,
                   interpolation="nearest")
    ax.set_xlabel("azimuth (deg, counter-clockwise from the sensor's x axis)")
    ax.set_ylabel(ylabel)
    ax.set_xticks(np.arange(-180, 181, 45))
    filled = float(img.mask.mean()) if img.mask.size else 0.0
    ax.set_title(f"range image {h}×{w} ({filled:.0%} of pixels hold a return)", fontsize=10)
    fig.colorbar(im, ax=ax, label="range (m)", pad=0.01, fraction=0.03)


def _bev_panel(fig, ax, xy, values, label: str, how: str, extent: float, cmap: str, cells: int = BEV_CELLS,
               title: str | None = None, lo_hi=None) -> None:
    cell = 2 * extent / cells
    grid = _raster(xy, values, np.array([-extent, -extent]), cell, (cells, cells), how)
    lo, hi = lo_hi or _limits(grid)
    im = ax.imshow(grid, origin="lower", extent=(-extent, extent, -extent, extent), cmap=_cmap(cmap, "white"),
                   vmin=lo, vmax=hi, interpolation="nearest")
    _bev_axes(ax, extent)
    for r in range(20, int(extent) + 1, 20):
        ax.add_patch(_circle(r))
    ax.plot([0], [0], marker=">", color="red", markersize=8, markeredgecolor="white", linestyle="none")
    if title:
        ax.set_title(title, fontsize=10)
    fig.colorbar(im, ax=ax, label=label, pad=0.01, fraction=0.046, shrink=0.85)


def _circle(r: float):
    from matplotlib.patches import Circle

    return Circle((0, 0), r, fill=False, edgecolor="#999999", linewidth=0.6, linestyle=":")


def _bev_axes(ax, extent: float) -> None:
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, forward)")
    ax.set_ylabel("y (m, left)")
    ax.grid(True, color="#cccccc", linewidth=0.4)
    ax.set_axisbelow(True)


def _frame_bev(fig, ax, cloud, extent: float, title_prefix: str = "") -> None:
    xyz = np.asarray(cloud.xyz, dtype=np.float64)
    if cloud.intensity is not None and len(cloud.intensity) == len(xyz):
        values, label, how, cmap, what = cloud.intensity, "intensity (mean per cell)", "mean", "viridis", "intensity"
    else:
        values, label, how, cmap, what = xyz[:, 2], "height z (m, highest point per cell)", "max", "viridis", "height"
    shown = int(np.count_nonzero((np.abs(xyz[:, 0]) <= extent) & (np.abs(xyz[:, 1]) <= extent)))
    title = f"{title_prefix}bird's-eye view by {what}, ±{extent:g} m ({shown:,} of {len(xyz):,} points)"
    _bev_panel(fig, ax, xyz[:, :2], values, label, how, extent, cmap, title=title)


def view_frame(cloud, title: str | None = None, *, nbytes: int | None = None, extent: float = EXTENT_M):
    """One decoded frame (a :class:`reccodec.Cloud`): its range image coloured by range (projected
    with the frame's own sensor, or the ``kitti-hdl64`` preset when it names none) above a
    bird's-eye view coloured by intensity (height without one), within ±``extent`` metres. The
    title gives ``title`` (e.g. the file name), then codec, sensor, points and ``nbytes``."""
    sensor, fallback = _sensor_of(cloud)
    fig = _figure(10.0, 11.0)
    top, bottom = fig.subfigures(2, 1, height_ratios=[1, 3.2])
    _range_panel(top, top.subplots(), cloud, sensor)
    _frame_bev(bottom, bottom.subplots(), cloud, extent)
    head = f"{title}\n" if title else ""
    fig.suptitle(head + _describe(cloud, nbytes, sensor, fallback), fontsize=11)
    return fig


# --------------------------------------------------------------------------- an archive
def _level(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) taking world points to map coordinates: z up (the mean of the sensors' z axes), x the
    first posed frame's heading, origin at its position."""
    R = poses[:, :3, :3]
    up = R[:, :, 2].mean(axis=0)
    up /= np.linalg.norm(up) or 1.0
    fwd = R[0, :, 0] - (R[0, :, 0] @ up) * up
    if np.linalg.norm(fwd) < 1e-6:
        fwd = np.eye(3)[int(np.argmin(np.abs(up)))]
        fwd = fwd - (fwd @ up) * up
    fwd /= np.linalg.norm(fwd)
    M = np.stack([fwd, np.cross(up, fwd), up])
    return M, poses[0, :3, 3].copy()


def _merged(archive, posed: list[int], poses: np.ndarray, voxel: float, max_frames: int, M, t0):
    """Every k-th posed frame decoded, moved into map coordinates and voxel-downsampled."""
    from ..batch.extract import VoxelMap

    step = max(1, math.ceil(len(posed) / max(1, max_frames)))
    used = posed[::step]
    acc = VoxelMap(voxel)
    for i in used:
        c = archive[i]
        P = poses[i]
        world = np.asarray(c.xyz, dtype=np.float64) @ P[:3, :3].T + P[:3, 3]
        acc.add((world - t0) @ M.T)
    return acc.points(), used, step


def _search_fn(archive, first: int, k: int):
    """A function frame → matches (best first, ``index`` the frame number): one database of the
    archive's latents built once when its frames carry them, else :meth:`Archive.search` per call."""
    header = archive.header(first)
    if not isinstance(header.get("latent"), dict):
        return lambda i: archive.search(i, k=k)
    from ..search.retrieve import DEFAULT_PREFILTER, DEFAULT_ROLLS, LatentDB, query_from_rec

    state = {}

    def search(i):
        q, model = query_from_rec(archive.path, i, rolls=DEFAULT_ROLLS)
        if "db" not in state:
            state["db"] = LatentDB.from_paths([archive.path], model)
        return [m for m in state["db"].search(q, k=k, prefilter=DEFAULT_PREFILTER) if m.entry.frame != i]

    return search


def _loops(archive, posed: list[int], every: int | None, gap: int, min_score: float, max_queries: int):
    """For every k-th posed frame its best match at least ``gap`` frames away scoring ≥ ``min_score``:
    (list of (query, match frame, score, distance_m), frames queried, why the search failed or None)."""
    n = len(archive)
    if n <= gap or not posed or (every is None and max_queries < 1):
        return [], [], None
    from ..errors import RecError, one_line

    every = every or max(1, math.ceil(len(posed) / max(1, max_queries)))
    queries = posed[::every]
    found = []
    try:
        search = _search_fn(archive, queries[0], min(n - 1, 2 * gap + 8))
        ranked = [(i, search(i)) for i in queries]
    except RecError as exc:  # frames without descriptors: the picture without loops says why
        return [], queries, one_line(exc).replace(f"{archive.path}: ", "")
    for i, matches in ranked:
        for m in matches:
            j = int(m.entry.frame if getattr(m, "entry", None) is not None else m.index)
            if abs(j - i) >= gap:
                if m.score >= min_score:
                    found.append((i, j, float(m.score), m.distance_m))
                break
    return found, queries, None


def view_archive(archive, title: str | None = None, *, voxel: float = 0.5, color: str = "height",
                 max_frames: int = MAP_FRAMES, every: int | None = None, gap: int = 30,
                 min_score: float = 0.75, max_queries: int = LOOP_QUERIES, extent: float = EXTENT_M,
                 stats: dict | None = None):
    """An opened archive (:func:`reccodec.open`) from above: the frames moved by their poses into
    one map (at most ``max_frames`` of them, every k-th, ``voxel``-downsampled; coloured by
    ``color``: ``height`` or ``density``), the trajectory, and loop closures: for every
    ``every``-th frame (default: ``max_queries`` frames spread over the drive) its best match at
    least ``gap`` frames away scoring ĉ ≥ ``min_score``, green where the poses agree within 5 m,
    red where they do not. Without poses, the first frame's bird's-eye view, and the title says so.
    ``stats``, when given, receives the counts and seconds of each step."""
    if color not in ("height", "density"):
        raise ValueError(f"color is 'height' or 'density', not {color!r}")
    from ..errors import InputError

    stats = {} if stats is None else stats
    n = len(archive)
    if not n:
        raise InputError(f"{archive.path}: the archive holds no frames")
    poses = archive.poses
    posed = [i for i in range(n) if np.isfinite(poses[i]).all()]
    head = f"{title}\n" if title else ""
    h0 = archive.header(0)
    sensor = h0.get("sensor", {}).get("name") if isinstance(h0.get("sensor"), dict) else None
    size = _archive_bytes(archive)
    what = f"{n:,} frames · codec {h0.get('codec', '?')} · sensor {sensor or '?'}"
    what += f" · {size:,} bytes" if size else ""
    if not posed:
        fig = _figure(10.0, 9.6)
        t = time.perf_counter()
        cloud = archive[0]
        _frame_bev(fig, fig.subplots(), cloud, extent, title_prefix="frame 0: ")
        stats.update(map_s=time.perf_counter() - t, frames_merged=0, loops_s=0.0, queries=0, loops=0)
        fig.suptitle(f"{head}{what}\nno poses in this archive: no map, no trajectory; frame 0 shown", fontsize=11)
        return fig

    M, t0 = _level(poses[posed])
    traj = (poses[posed, :3, 3] - t0) @ M.T
    t = time.perf_counter()
    pts, used, step = _merged(archive, posed, poses, voxel, max_frames, M, t0)
    stats.update(map_s=time.perf_counter() - t, frames_merged=len(used), map_points=len(pts))
    t = time.perf_counter()
    loops, queries, failed = _loops(archive, posed, every, gap, min_score, max_queries)
    stats.update(loops_s=time.perf_counter() - t, queries=len(queries), loops=len(loops), loop_error=failed)

    lo = traj[:, :2].min(axis=0) - extent
    hi = traj[:, :2].max(axis=0) + extent
    inside = pts[(pts[:, :2] >= lo).all(axis=1) & (pts[:, :2] <= hi).all(axis=1), :2]
    if len(inside):  # no more than the map holds
        lo = np.maximum(lo, np.minimum(np.percentile(inside, 0.2, axis=0), traj[:, :2].min(axis=0)) - 2.0)
        hi = np.minimum(hi, np.maximum(np.percentile(inside, 99.8, axis=0), traj[:, :2].max(axis=0)) + 2.0)
    span = hi - lo
    cell = max(voxel, float(span.max()) / MAP_CELLS)
    shape = (max(1, int(math.ceil(span[1] / cell))), max(1, int(math.ceil(span[0] / cell))))
    aspect = shape[0] / shape[1]
    fig = _figure(10.0, min(14.0, max(5.0, 8.0 * aspect + 1.8)))
    ax = fig.subplots()
    if color == "height":
        grid = _raster(pts[:, :2], pts[:, 2], lo, cell, shape, "max")
        vlo, vhi = _limits(grid, 2, 98)
        im = ax.imshow(grid, origin="lower", extent=(lo[0], lo[0] + shape[1] * cell, lo[1], lo[1] + shape[0] * cell),
                       cmap=_cmap("cividis", "white"), vmin=vlo, vmax=vhi, interpolation="nearest")
        label = "height (m above the first pose, highest point per cell)"
    else:
        from matplotlib.colors import LogNorm

        grid = _raster(pts[:, :2], None, lo, cell, shape, "count")
        im = ax.imshow(grid, origin="lower", extent=(lo[0], lo[0] + shape[1] * cell, lo[1], lo[1] + shape[0] * cell),
                       cmap=_cmap("cividis", "white"), norm=LogNorm(vmin=1, vmax=max(2.0, float(np.nanmax(grid)))),
                       interpolation="nearest")
        label = f"voxels of {voxel:g} m per cell"
    fig.colorbar(im, ax=ax, label=label, pad=0.01, fraction=0.046, shrink=0.8)
    _trajectory(ax, traj)
    ax.plot(traj[0, 0], traj[0, 1], "o", color="#2b8a3e", markersize=8, markeredgecolor="white", label="first frame")
    ax.plot(traj[-1, 0], traj[-1, 1], "s", color="#c92a2a", markersize=7, markeredgecolor="white", label="last frame")
    pos = {f: traj[k] for k, f in enumerate(posed)}
    agree = [lp for lp in loops if lp[3] is not None and lp[3] <= AGREE_M]
    for kind, group, colour in (("poses agree", agree, "#12b886"),
                                ("poses > 5 m apart", [lp for lp in loops if lp not in agree], "#d020c8")):
        for k, (i, j, score, dist) in enumerate(group):
            if i in pos and j in pos:
                arc = _arc(pos[i][:2], pos[j][:2])
                ax.plot(arc[:, 0], arc[:, 1], color=colour, linewidth=1.6, alpha=0.95,
                        label=f"loop closure, {kind} ({len(group)})" if k == 0 else None)
                ax.plot(arc[[0, -1], 0], arc[[0, -1], 1], "o", color=colour, markersize=4)
                if len(loops) <= 12:  # a label per loop while they stay legible
                    far = "" if dist is None else f", {dist:.0f} m"
                    ax.annotate(f"{i}→{j}: ĉ {score:.2f}{far}", arc[len(arc) // 2], fontsize=8, color=colour,
                                ha="center", va="top", xytext=(0, -3), textcoords="offset points",
                                bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.75))
    ax.set_xlim(lo[0], lo[0] + shape[1] * cell)
    ax.set_ylim(lo[1], lo[1] + shape[0] * cell)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, the first frame's heading)")
    ax.set_ylabel("y (m, left of it)")
    ax.grid(True, color="#dddddd", linewidth=0.4)
    ax.legend(loc="upper right", fontsize=8, framealpha=0.85)
    every_txt = "every frame" if step == 1 else f"every {_nth(step)} frame"
    missing = n - len(posed)
    pose_txt = f"; {missing:,} frames without a pose left out" if missing else ""
    loop_txt = (f"loop search failed: {failed}" if failed else
                f"loop search: {len(queries)} frames queried, {len(loops)} with a match of ĉ ≥ {min_score:g} "
                f"at least {gap} frame{'s' if gap != 1 else ''} away" if queries else
                "loop search: off" if every is None and max_queries < 1 else
                f"loop search: none (fewer than {gap + 1} frames)")
    fig.suptitle(f"{head}{what}\nmap: {len(used)} of {n:,} frames ({every_txt}), voxel {voxel:g} m, "
                 f"{len(pts):,} voxels{pose_txt}\n{loop_txt}", fontsize=10.5)
    return fig


def _arc(a: np.ndarray, b: np.ndarray, bulge: float = 0.25, n: int = 32) -> np.ndarray:
    """A curve from ``a`` to ``b`` bowed to one side (a loop along a straight street stays visible
    beside the trajectory instead of on it)."""
    d = b - a
    mid = (a + b) / 2 + bulge * np.array([-d[1], d[0]])
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 2 * a + 2 * (1 - t) * t * mid + t**2 * b


def _nth(k: int) -> str:
    return f"{k}{'th' if 10 <= k % 100 <= 20 else {1: 'st', 2: 'nd', 3: 'rd'}.get(k % 10, 'th')}"


def _trajectory(ax, traj: np.ndarray) -> None:
    """The poses joined in frame order; a jump far longer than the usual step (frames missing
    from the drive) is dotted, not drawn as travelled."""
    step = np.linalg.norm(np.diff(traj[:, :2], axis=0), axis=1)
    jump = step > max(10.0, 10.0 * float(np.median(step))) if len(step) else np.zeros(0, bool)
    cuts = np.flatnonzero(jump) + 1
    for k, seg in enumerate(np.split(np.arange(len(traj)), cuts)):
        ax.plot(traj[seg, 0], traj[seg, 1], color="#e8590c", linewidth=1.8,
                label=f"trajectory ({len(traj):,} poses)" if k == 0 else None)
    for k, c in enumerate(cuts):
        ax.plot(traj[c - 1 : c + 1, 0], traj[c - 1 : c + 1, 1], color="#e8590c", linewidth=1.0, linestyle=":",
                label="frames missing between two poses" if k == 0 else None)


def _archive_bytes(archive) -> int | None:
    import os

    try:
        return os.path.getsize(archive.path)
    except (OSError, TypeError):
        return None
