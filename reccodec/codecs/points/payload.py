"""The ``points`` payload: ring-coded points, fallback grid points, raw points, intensity.

See docs/FORMAT.md ("points payload") for the byte layout. The writer emits version 2 (rings
and intensity through :mod:`.core`); version 1 (static tables and ANS for everything) still
decodes. Decoded order: ring points (rings by decreasing elevation, each in azimuth order), then
fallback points sorted by grid cell, then raw points in input order.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np
import zstandard

from ...errors import CodecError
from ...numeric import median_int
from ..varint import read_varint, read_varints, write_varint, write_varints
from . import core, fallback, intensity as inten, octree, path
from .grid import detect_grid, grid_indices, grid_values
from .coder import CodingError, Decoder, Encoder, Tables, unzigzag, zigzag
from .geometry import N_OCTX, N_RCTX, Frame, RingLayout, lg, offset_contexts, range_contexts, reference_index
from ...sensor import LaserTable
from ...sensor.lasers import rotate
from .ring import GIVEN_TOL, assign, azimuth_step, firing_rings, lookup_tolerance, valid_ring

MAGIC = b"RPT"
VERSION = 3  # the writer's; versions 1 and 2 still decode
DEFAULT_LEVEL = 5
FIXED_TABLE_MAX = 9  # levels that code against a trusted table without refitting it (all: +0.1 % bytes)
FIXED_MIN_SHARE = 0.9  # ... when this share of the points lands on its rings
#: independently coded ring segments per level (1..9): parallel coding, never set by the thread count
SEGMENTS = (None, 4, 4, 4, 2, 2, 2, 1, 1, 1)
REST_OCTREE, REST_EXACT = 1, 2  # rest-mode bits (version 3): octree cells, an exact grid the input sits on
MODE_ROTATED = 4  # ... and ring points coded in a tilted mount's sensor frame
ROTATE_MIN, ROTATE_MAX = 1.0, 30.0  # degrees: smaller tilts are the first-order head tilt
EXACT_MIN = 32  # fewest other points worth a grid search
EXACT_FINEST = 0.25  # an exact grid finer than this share of the cubic step costs more than it saves
OCTREE_MIN = 16
MARGIN = 0.98  # steps use 98 % of the error budget; float32 rounding and libm differences use the rest
MAX_POINTS = 1 << 26
R_LIMIT = 1 << 31
_HEAD = struct.Struct("<7d3d")


def steps(e: float, split: float = 1.5) -> tuple[float, float, float]:
    """(s_r, s_t, s_f) with s_r = split·s_t and s_r² + 2 s_t² = (2·MARGIN·e)²; s_f for the grid."""
    b = 2 * MARGIN * e
    s_t = b / np.sqrt(split * split + 2)
    return float(split * s_t), float(s_t), float(b / np.sqrt(3))


def slack(p: np.ndarray, e: float, norm: bool = False) -> np.ndarray:
    """Per point: room for float32 rounding flips of its decoded coordinates (two ulps each), from
    its largest coordinate, or with ``norm`` from its length (a bound in every rotated frame)."""
    p = np.asarray(p, dtype=np.float64)
    if norm:
        m = np.sqrt(p[:, 0] * p[:, 0] + p[:, 1] * p[:, 1] + p[:, 2] * p[:, 2]) + e
    else:
        a = np.abs(p)
        m = np.maximum(np.maximum(a[:, 0], a[:, 1]), a[:, 2]) + e
    return 2.0 * np.sqrt(3) * np.spacing(m.astype(np.float32)).astype(np.float64)


EL_Q, OFF_Q, PH_Q = 1e-4, 1e-4, 1 << 16  # laser table units: degrees, metres, azimuth steps


def _quantize_lasers(el_deg, off, ph, daz):
    return (np.round(np.asarray(el_deg) / EL_Q).astype(np.int64), np.round(np.asarray(off) / OFF_Q).astype(np.int64),
            np.round(np.asarray(ph) / daz * PH_Q).astype(np.int64))


def _dequantize_lasers(eq, oq, pq, daz):
    return eq * EL_Q, oq * OFF_Q, pq * (daz / PH_Q)


def _pack_lasers(eq, oq, pq, counts) -> bytes:
    """Per laser: zigzag varints of the elevation and offset steps from the laser before, the phase, then the count."""
    de, do = np.diff(eq, prepend=0), np.diff(oq, prepend=0)
    v = np.stack([de, do, np.asarray(pq, np.int64), np.asarray(counts, np.int64)], axis=1).astype(np.int64)
    z = v.copy()
    z[:, :3] = zigzag(v[:, :3])
    return write_varints(z)


def _unpack_lasers(buf: bytes, pos: int, L: int):
    u, pos = read_varints(buf, pos, 4 * L, max_bits=40, error=CodingError, too_large="bad laser table")
    vals = u.reshape(L, 4)
    vals[:, :3] = unzigzag(vals[:, :3])
    return np.cumsum(vals[:, 0]), np.cumsum(vals[:, 1]), vals[:, 2], vals[:, 3], pos


def _value_crc(rings, gq, K, gorder=None) -> int:
    """CRC-32 of the decoded integers (int32 little-endian, decoding order): c, R, X, Y, grid
    cells, intensity. ``rings``: the c, R, X and Y arrays, each a list of consecutive pieces (the
    ring segments), ``K`` the intensity's pieces (or None), and ``gorder`` the cells' decoding
    order when it is not theirs (the octree's), so that nothing is concatenated or permuted."""
    crc = 0
    for a in [v for piece in rings for v in piece]:
        crc = _crc32_i4(a, crc)
    if gorder is None:
        crc = _crc32_i4(gq.reshape(-1), crc)
    else:
        for i in range(0, len(gorder), _CHUNK):
            crc = zlib.crc32(np.ascontiguousarray(gq[gorder[i:i + _CHUNK]], dtype="<i4"), crc)
    for a in list(K) if K is not None else []:
        crc = _crc32_i4(a, crc)
    return crc


def _crc32_i4(a: np.ndarray, crc: int) -> int:
    """CRC-32 of ``a`` as int32 little-endian, continuing ``crc``."""
    if a.dtype == np.int32 and a.flags.c_contiguous:
        return zlib.crc32(a, crc)
    for i in range(0, len(a), _CHUNK):  # other types in chunks: no full-size copy
        crc = zlib.crc32(np.ascontiguousarray(a[i:i + _CHUNK], dtype="<i4"), crc)
    return crc


_CHUNK = 1 << 15


def _gather(src: np.ndarray, parts, n: int, dtype) -> np.ndarray:
    """``src`` at the concatenated index arrays ``parts`` (n in all) as ``dtype``, in chunks."""
    out = np.empty(n, dtype)
    o = 0
    for idx in parts:
        for i in range(0, len(idx), _CHUNK):
            j = idx[i:i + _CHUNK]
            out[o:o + len(j)] = src[j]
            o += len(j)
    return out


def _segcumsum(v: np.ndarray, reset: np.ndarray, lr: np.ndarray | None = None) -> np.ndarray:
    """Cumulative sums restarting at every reset; ``lr`` (index of the last reset) may be given."""
    cs = np.cumsum(v)
    if lr is None:
        lr = np.maximum.accumulate(np.where(reset, np.arange(len(v)), 0))
    return cs - (cs[lr] - v[lr])


# =========================================================================== encoder


def encode(
    xyz: np.ndarray,
    intensity: np.ndarray | None,
    max_error: float,
    table: LaserTable | None,
    ring_attr=None,
    intensity_bits: int | None = None,
    split: float = 1.5,
    level: int = DEFAULT_LEVEL,
    threads: int = 1,
    fixed: bool = False,
    keep_azimuth: bool = True,
) -> tuple[bytes, dict]:
    """Encode finite points at ``level`` (1 fastest … 9 smallest); returns (payload, stats).

    With ``fixed`` (a table the caller trusts: a stream's table from an earlier frame, a user's)
    levels up to FIXED_TABLE_MAX code against ``table`` as it is (a ring lookup, no refit);
    otherwise the table is refitted to the cloud, and ``stats["table"]`` is the refitted one.
    ``threads`` codes the level's ring segments in parallel; the bytes do not depend on it.
    ``stats["azimuth"]`` holds the points' azimuths for the descriptors, unless ``keep_azimuth``
    is false (they are freed once the rings are coded).
    """
    level = check_level(level)
    xin = np.asarray(xyz)
    out32 = xin.dtype != np.float64
    # float32 points go to the compiled path as they are (no float64 copy of the cloud)
    f32 = xin.dtype == np.float32 and xin.ndim == 2 and xin.shape[1:] == (3,) and xin.flags.c_contiguous
    p = xin if f32 and path.compiled() else np.asarray(xyz, dtype=np.float64)
    n = len(p)
    if n > MAX_POINTS:
        raise CodecError(f"too many points ({n}) for one frame")
    s_r, s_t, s_f = steps(max_error, split)
    rot = mount_rotation(table)
    if rot is not None:  # a tilted mount: the rings are coded in the sensor frame
        p = rotate(p, rot[0])
        table = LaserTable(table.elevations, table.offsets, table.azimuth_step, None, ordered=False)
    phi = path.azimuth(p)

    # ---- rings
    L = 0
    fr = None
    refit = False
    ring = None
    rp = np.zeros(0, np.int64)
    c = R = X = Y = np.zeros(0, np.int64)
    counts = np.zeros(0, np.int64)
    if n >= 16:
        use_fixed = fixed and level <= FIXED_TABLE_MAX
        while True:
            ring, tab, tilt, daz, refit, tol = _rings(p, table, ring_attr, phi, use_fixed)
            if tab is None:
                break
            L = len(tab)
            cs, sn = path.phase_sums(phi, ring, L, daz)
            ph = np.where((cs != 0) | (sn != 0), np.arctan2(sn, cs) * (daz / (2 * np.pi)), 0.0)
            ph = ph.astype(np.float32).astype(np.float64)
            lq = _quantize_lasers(np.asarray(tab.elevations), tab.offset_array(), ph, daz)
            fr = Frame(*_dequantize_lasers(*lq, daz), tilt, s_r, s_t, daz)
            rank = np.empty(L, np.int64)
            rank[np.argsort(-fr.el, kind="stable")] = np.arange(L)
            # the float32 room from the point's norm when it is rotated back: a bound in any frame
            norm = rot is not None
            room = None if path.compiled() or not out32 else slack(p, max_error, norm)
            rp, c, R, X, Y, counts = path.ring_points(p, phi, ring, rank, fr, max_error, (1 + norm) if out32 else 0,
                                                      room, tol)
            if not use_fixed or len(rp) >= FIXED_MIN_SHARE * n:
                break
            use_fixed = False  # the stream's table no longer fits: refit on this cloud
    rest = path.rest(n, rp)
    del ring
    if not keep_azimuth:
        phi = None

    # ---- the other points: an exact grid the input sits on, else the cubic grid of step s_f
    vr = xin[rest]
    exact = _exact_grid(vr, s_f) if len(rest) >= EXACT_MIN else None
    if exact is not None:
        qv, offv, kmin, gq = exact
        gok = np.ones(len(rest), bool)
        origin = offv
    else:
        qv = offv = kmin = None
        origin = np.asarray(vr.min(axis=0), dtype=np.float64) if len(rest) else np.zeros(3)
        top = (np.asarray(vr.max(axis=0), dtype=np.float64) - origin) / s_f if len(rest) else np.zeros(3)
        gq, gok = fallback.grid(vr, s_f, origin, np.int32 if float(top.max()) < 2**31 - 2 else np.int64)
        _grid_check(vr, gq, gok, s_f, origin, max_error, out32)
    del vr
    if gok.all():
        gp, rawp = rest, rest[:0]
    else:
        gp, rawp, gq = rest[gok], rest[~gok], gq[gok]
    del rest, gok
    go = fallback.sort_order(gq)
    gp = gp[go]
    gq = gq[go]
    del go
    ideal = []
    t_F = fallback.fit_tables(gq, ideal)
    table_bits = 8 * sum(len(t.to_bytes()) for t in t_F)
    # the octree where its estimate beats the sorted grid's deltas: the grid's stream is coded
    # only when it can win, as its size is never below its ideal size less 64 bits and 0.2 %
    est = (octree.estimate_bits(gq) if len(gq) >= OCTREE_MIN and int(gq.max()) < 1 << octree.MAX_DEPTH
           else None)
    words = b""
    if len(gq) and (est is None or est >= table_bits + 0.998 * ideal[0] - 64):
        enc = Encoder()
        fallback.encode(enc, gq, t_F)
        words = enc.finish().astype("<u4").tobytes()
        use_octree = est is not None and est < 8 * len(words) + table_bits
    else:
        use_octree = est is not None
    if use_octree:
        t_F, words = fallback.fit_tables(gq[:0]), b""

    # ---- column steps
    nr = len(rp)
    ends = np.cumsum(counts)
    dtyp = path.typical_step(c, counts)
    treset = 4 * dtyp

    # ---- intensity (output order: ring, grid, raw)
    has_i = intensity is not None
    K = None
    octs = b""
    gorder = None
    if has_i:
        # the values in output order first (to_ints maps each value alone: the same integers)
        v = _gather(np.asarray(intensity).reshape(-1), (rp, gp, rawp), n, np.float32) if n else np.zeros(0)
    ng = len(gp)
    del gp  # the grid points' indices: only their count from here
    del rp  # its own block: freed here
    if has_i:
        imode, iscale, ioff, K, *pal = inten.to_ints(v, intensity_bits)
        del v
    if use_octree:
        octs, oo = octree.encode(gq, K[nr:nr + ng] if has_i else None)
        gorder = oo  # the cells in the octree's order: only the value CRC reads them
        if has_i:
            K[nr:nr + ng] = K[nr:nr + ng][oo]
    krest = K[nr + ng:] if use_octree and has_i else (K[nr:] if has_i else None)

    # ---- ring segments, coded independently (in parallel with threads > 1)
    seg = segments(counts, level)
    cuts = np.concatenate([[0], ends])[seg]
    jobs = []
    for s in range(len(seg) - 1):
        a, b = cuts[s], cuts[s + 1]
        last = s == len(seg) - 2
        jobs.append((counts[seg[s]:seg[s + 1]], c[a:b], R[a:b], X[a:b], Y[a:b],
                     K[a:b] if has_i else None, krest if last else None))
    streams = _run(lambda j: core.encode(j[0], dtyp, treset, *j[1:], level=level), jobs, threads)


    # ---- side section (zstd): laser table, fallback model tables
    side = bytearray()
    if L:
        side += _pack_lasers(*lq, counts[rank])  # counts per laser, table order
    for t in t_F:
        side += t.to_bytes()
    zside = zstandard.ZstdCompressor(level=19 if level > 2 else 3).compress(bytes(side))

    raw = np.asarray(xin[rawp], dtype=np.float64).astype("<f4" if out32 else "<f8").tobytes()
    flags = (1 if has_i else 0) | (0 if out32 else 2)
    rest_mode = (REST_OCTREE if use_octree else 0) | (REST_EXACT if exact is not None else 0) \
        | (MODE_ROTATED if rot is not None and nr else 0)
    head = bytearray(MAGIC + bytes([VERSION, flags, level, rest_mode]))
    for v in (n, nr, ng, len(rawp), L, dtyp, treset, len(zside), len(words) // 4, len(octs), len(streams)):
        head += write_varint(int(v))
    for s, st in enumerate(streams):
        head += write_varint(int(seg[s + 1] - seg[s])) + write_varint(len(st))
    tilt = fr.tilt if fr is not None else np.zeros(2)
    daz = fr.daz if fr is not None else 0.0
    head += _HEAD.pack(max_error, s_r, s_t, s_f, daz, float(tilt[0]), float(tilt[1]), *[float(v) for v in origin])
    if exact is not None:
        head += struct.pack("<3d", *[float(v) for v in qv]) + write_varints(zigzag(np.asarray(kmin, np.int64)))
    if rest_mode & MODE_ROTATED:
        head += struct.pack("<2f", *rot[1])
    if has_i:
        head += struct.pack("<Bdd", imode, iscale, ioff)
        if imode == inten.PALETTE:
            head += inten.pack_palette(pal[0])
    head += struct.pack("<I", _value_crc([[c], [R], [X], [Y]], gq, None if K is None else [K], gorder))
    body = b"".join([bytes(head), zside, words, octs, *streams, raw])
    blob = body + struct.pack("<I", zlib.crc32(body))
    stats = {"points": n, "ring_coded": int(nr), "fallback": int(ng), "raw": int(len(rawp)), "lasers": L,
             "intensity_lossy": bool(has_i and imode == inten.LOSSY), "level": level,
             "rest": ("octree" if use_octree else "grid") + (", exact" if exact is not None else ""),
             "azimuth": phi if rot is None else None}  # atan2(y, x) of the input points, for the descriptors
    if refit and nr and (not fixed or level <= FIXED_TABLE_MAX):  # a first fit, or the fixed table failed
        stats["table"] = refined_table(tab, fr.tilt, fr.daz, rot[1] if rot is not None else None)
    return blob, stats


def _grid_check(v: np.ndarray, gq: np.ndarray, gok: np.ndarray, s_f: float, origin: np.ndarray, e: float,
                out32: bool) -> None:
    """Clears ``gok`` where a cell decodes (origin + cell·s_f in f64, rounded to the output's
    float type) farther than e from its point of ``v``: the very values the decoder makes, so the
    check is exact (in chunks: small temporaries)."""
    lim = e * (1 - 1e-9)
    for a in range(0, len(v), _CHUNK):
        q = fallback.cells_xyz(gq[a:a + _CHUNK], s_f, origin)
        ref = np.asarray(v[a:a + _CHUNK], dtype=np.float64)
        if out32 and v.dtype != np.float32:
            ref = ref.astype(np.float32).astype(np.float64)
        np.subtract(q.astype(np.float32) if out32 else q, ref, out=q)
        np.square(q, out=q)
        gok[a:a + len(q)] &= np.sqrt(q.sum(axis=1)) <= lim


def _exact_grid(v: np.ndarray, s_f: float):
    """(q, offset, kmin, cells) when every point of ``v`` sits exactly on a per-axis grid
    (:func:`~.grid.detect_grid`) not much finer than the cubic grid's step: the cells are the
    grid indices less their minimum, and decode to the input bit for bit."""
    g = detect_grid(v, EXACT_FINEST * s_f)
    if any(a is None for a in g) or min(q for q, _ in g) < EXACT_FINEST * s_f:
        return None
    qv = np.array([q for q, _ in g])
    offv = np.array([o for _, o in g])
    k = np.stack([grid_indices(v[:, j], qv[j], offv[j]) for j in range(3)], axis=1)
    kmin = k.min(axis=0)
    cells = k - kmin
    if cells.max() >= fallback.LIMIT or np.abs(kmin).max() >= 1 << 52:
        return None
    return qv, offv, kmin, cells


def _exact_xyz(cells, qv, offv, kmin, dtype) -> np.ndarray:
    return np.stack([grid_values(cells[:, j] + kmin[j], qv[j], offv[j], dtype) for j in range(3)], axis=1)


def check_level(level) -> int:
    """The level as an int in 1..9, else a CodecError."""
    if isinstance(level, bool) or not isinstance(level, (int, np.integer)) or not 1 <= int(level) <= 9:
        raise CodecError(f"--level must be an integer 1..9 for points (1 fastest, 9 smallest), got {level!r}")
    return int(level)


def segments(counts: np.ndarray, level: int) -> np.ndarray:
    """Ring boundaries (coding order) of the level's independently coded segments: SEGMENTS[level]
    runs of consecutive rings, cut where the running point count passes each equal share (no
    empty segment; fewer segments when there are fewer rings)."""
    L = len(counts)
    k = min(SEGMENTS[level], max(L, 1))
    if k <= 1 or L == 0:
        return np.array([0, L], np.int64)
    cum = np.cumsum(counts)
    total = int(cum[-1])
    cuts = [0]
    for s in range(1, k):
        j = int(np.searchsorted(cum, (total * s) // k, side="right"))
        cuts.append(min(max(j, cuts[-1] + 1), L - (k - s)))
    cuts.append(L)
    return np.array(cuts, np.int64)


def _run(fn, jobs, threads: int):
    if threads <= 1 or len(jobs) <= 1:
        return [fn(j) for j in jobs]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(min(threads, len(jobs))) as ex:
        return list(ex.map(fn, jobs))


def _sincos(x: float) -> tuple[float, float]:
    """sin and cos of |x| ≤ 0.6 by their series (no maths library: the same bits everywhere)."""
    x2, s, c = x * x, 1.0, 1.0
    for k in range(13, 0, -1):
        s = 1.0 - x2 * s / ((2 * k) * (2 * k + 1))
        c = 1.0 - x2 * c / ((2 * k - 1) * (2 * k))
    return x * s, c


def mount_rotation(table: LaserTable | None):
    """(R, (roll, pitch) as float32 degrees) when a table's tilt is too large for the first-order
    head tilt (over ROTATE_MIN degrees): R = R_y(pitch)·R_x(roll) takes cloud points into the
    sensor frame, where its rings are level. Else None."""
    if table is None or table.tilt is None:
        return None
    roll, pitch = (float(np.float32(v)) for v in table.tilt)
    if max(abs(roll), abs(pitch)) <= ROTATE_MIN or max(abs(roll), abs(pitch)) > ROTATE_MAX:
        return None
    return rotation_matrix(roll, pitch), (roll, pitch)


def rotation_matrix(roll: float, pitch: float) -> np.ndarray:
    """R_y(pitch)·R_x(roll) (degrees) from series sines: encoder and decoder build the same R."""
    sa, ca = _sincos(roll * (np.pi / 180))
    sb, cb = _sincos(pitch * (np.pi / 180))
    rx = np.array([[1.0, 0.0, 0.0], [0.0, ca, -sa], [0.0, sa, ca]])
    ry = np.array([[cb, 0.0, sb], [0.0, 1.0, 0.0], [-sb, 0.0, cb]])
    return ry @ rx


def head_tilt(table: LaserTable) -> np.ndarray:
    """The first-order head tilt (a, b) of a table's tilt (roll, pitch): θ + a·cos φ + b·sin φ
    (zero when the tilt is coded as a rotation, :func:`mount_rotation`)."""
    if table.tilt is None or mount_rotation(table) is not None:
        return np.zeros(2)
    roll, pitch = table.tilt
    return np.array([np.radians(pitch), -np.radians(roll)]).astype(np.float32).astype(np.float64)


def refined_table(tab: LaserTable, tilt, daz: float, mount=None) -> LaserTable:
    """The table a frame was coded with (refitted lasers, head tilt, measured azimuth step, the
    mount's rotation), for the later frames of a stream to code against as it is
    (:data:`FIXED_TABLE_MAX`)."""
    roll, pitch = mount if mount is not None else (0.0, 0.0)
    roll, pitch = roll - float(np.degrees(tilt[1])), pitch + float(np.degrees(tilt[0]))
    t = None if roll == 0 and pitch == 0 else (roll, pitch)
    return LaserTable(tab.elevations, tab.offsets, float(np.degrees(daz)), t, ordered=False)


def fit_table(xyz: np.ndarray, table: LaserTable | None, ring_attr=None) -> LaserTable | None:
    """The table the codec refits to a cloud (lasers, head tilt, measured azimuth step), for a
    stream's later frames to code against as it is at levels up to FIXED_TABLE_MAX; None when
    no laser fits."""
    p = np.asarray(xyz, dtype=np.float64)[:, :3]
    if len(p) < 16:
        return None
    rot = mount_rotation(table)
    if rot is not None:
        p = rotate(p, rot[0])
        table = LaserTable(table.elevations, table.offsets, table.azimuth_step, None, ordered=False)
    ring, tab, tilt, daz, _, _ = _rings(p, table, ring_attr, path.azimuth(p), False)
    if tab is None or not np.any(ring >= 0):
        return None
    return refined_table(tab, tilt, daz, rot[1] if rot is not None else None)


def _rings(p, table, ring_attr, phi, fixed: bool):
    """(ring per point, table, head tilt (a, b), azimuth step in radians, refitted, tolerance):
    with ``fixed``, the table as it is, rings from the cloud's ring ids or firing order when
    they count its lasers, else by elevation; otherwise refitted to the cloud."""
    if fixed and table is not None and len(table) >= 2:
        tilt = head_tilt(table)
        if np.all(np.abs(tilt) < 0.2):
            daz = float(np.float32(np.radians(table.azimuth_step)))
            given = valid_ring(ring_attr, len(p))
            if given is None:
                given = firing_rings(p, phi=phi)
            if given is not None and int(given.max()) + 1 == len(table):
                return given, table, tilt, daz, False, GIVEN_TOL
            lk = path.Lookup(table.elevations, table.offset_array(), lookup_tolerance(table))
            return lk.rings(p, tilt), table, tilt, daz, False, 0.0
    ring, tab, tilt = assign(p, table, ring_attr, phi=phi)
    if tab is None:
        return ring, None, np.zeros(2), 0.0, False, 0.0
    # fitted floats the header carries are rounded to float32: their last float64 bits
    # differ between maths libraries, and the bitstream must not
    tilt = np.asarray(tilt, np.float64).astype(np.float32).astype(np.float64)
    daz = float(np.float32(np.radians(azimuth_step(p, ring, tab.azimuth_step, phi))))
    return ring, tab, tilt, daz, True, 0.0


# =========================================================================== decoder


def decode(blob: bytes, threads: int = 1) -> tuple[np.ndarray, np.ndarray | None, dict]:
    """(xyz N×3 float32 or float64, intensity float32 or None, info); ``threads`` decodes the
    ring segments in parallel."""
    try:
        with np.errstate(all="ignore"):
            return _decode(bytes(blob), threads)
    except (KeyboardInterrupt, SystemExit, MemoryError):
        raise
    except CodecError:
        raise
    except CodingError as exc:
        raise CodecError(f"corrupt points payload: {exc}") from None
    except BaseException as exc:  # constriction, zstd or numpy choking on garbage
        raise CodecError(f"corrupt points payload ({type(exc).__name__})") from None


def _decode(buf: bytes, threads: int = 1):
    if len(buf) < 9 or buf[:3] != MAGIC:
        raise CodingError("bad magic")
    ver = buf[3]
    if ver not in (1, 2, 3):
        raise CodingError(f"unsupported version {ver}")
    if zlib.crc32(buf[:-4]) != struct.unpack_from("<I", buf, len(buf) - 4)[0]:
        raise CodingError("checksum mismatch")
    flags = buf[4]
    if flags & ~3:
        raise CodingError("reserved flag bits set")
    has_i, out32 = bool(flags & 1), not flags & 2
    pos = 5
    level, rest_mode = core.DEFAULT_LEVEL, 0
    if ver == 3:
        level, rest_mode = buf[5], buf[6]
        if not 1 <= level <= 9:
            raise CodingError(f"bad level {level}")
        if rest_mode & ~(REST_OCTREE | REST_EXACT | MODE_ROTATED):
            raise CodingError("reserved rest-mode bits set")
        pos = 7
    vals = []
    for _ in range((9, 10, 11)[ver - 1]):
        v, pos = read_varint(buf, pos, error=CodingError)
        vals.append(v)
    n, nr, ng, nraw, L, dtyp, treset, nside, nwords = vals[:9]
    if n > MAX_POINTS or nr + ng + nraw != n or L > 1024 or treset > 1 << 20:
        raise CodingError("inconsistent header")
    seg_rings, seg_len = [L], [vals[9] if ver == 2 else 0]
    noct = vals[9] if ver == 3 else 0
    if (rest_mode & REST_OCTREE and nwords) or (noct and not rest_mode & REST_OCTREE):
        raise CodingError("inconsistent header")
    if ver == 3:
        nseg = vals[10]
        if not 1 <= nseg <= max(L, 1) or nseg > 64:
            raise CodingError("bad segment count")
        seg_rings, seg_len = [], []
        for _ in range(nseg):
            a, pos = read_varint(buf, pos, error=CodingError)
            b, pos = read_varint(buf, pos, error=CodingError)
            seg_rings.append(a)
            seg_len.append(b)
        if sum(seg_rings) != L or (L and min(seg_rings) < 1):
            raise CodingError("bad segments")
    ncore = sum(seg_len)
    if pos + _HEAD.size > len(buf):
        raise CodingError("truncated header")
    e, s_r, s_t, s_f, daz, ta, tb, ox, oy, oz = _HEAD.unpack_from(buf, pos)
    pos += _HEAD.size
    if not all(np.isfinite([e, s_r, s_t, s_f, daz, ta, tb, ox, oy, oz])) or min(s_r, s_t, s_f) <= 0:
        raise CodingError("bad geometry constants")
    if L and not (1e-6 < daz <= 0.2):
        raise CodingError("bad azimuth step")
    if rest_mode & REST_EXACT:
        if pos + 24 > len(buf):
            raise CodingError("truncated header")
        qv = np.array(struct.unpack_from("<3d", buf, pos))
        kz, pos = read_varints(buf, pos + 24, 3, max_bits=64, error=CodingError, too_large="bad grid")
        kmin = unzigzag(kz)
        if not np.isfinite(qv).all() or qv.min() <= 0 or np.abs(kmin).max() >= 1 << 52:
            raise CodingError("bad grid")
    Rm = None
    if rest_mode & MODE_ROTATED:
        if pos + 8 > len(buf):
            raise CodingError("truncated header")
        roll, pitch = struct.unpack_from("<2f", buf, pos)
        pos += 8
        if not (np.isfinite(roll) and np.isfinite(pitch)) or max(abs(roll), abs(pitch)) > ROTATE_MAX:
            raise CodingError("bad mount rotation")
        Rm = rotation_matrix(float(roll), float(pitch))
    palette = None
    if has_i:
        if pos + 17 > len(buf):
            raise CodingError("truncated header")
        imode, iscale, ioff = struct.unpack_from("<Bdd", buf, pos)
        pos += 17
        if imode not in ((1, 2, 3, 4) if ver >= 3 else (1, 2, 3)) or not (np.isfinite(iscale) and np.isfinite(ioff)):
            raise CodingError("bad intensity mode")
        if imode == inten.PALETTE:
            palette, pos = inten.unpack_palette(buf, pos, n, CodingError)
    if pos + 4 > len(buf):
        raise CodingError("truncated header")
    (vcrc,) = struct.unpack_from("<I", buf, pos)
    pos += 4
    rawsize = nraw * 3 * (4 if out32 else 8)
    if pos + nside + 4 * nwords + noct + ncore + rawsize + 4 != len(buf):
        raise CodingError("payload length does not match its header")
    side = zstandard.ZstdDecompressor().decompress(buf[pos : pos + nside], max_output_size=1 << 22)
    pos += nside
    words = np.frombuffer(buf, dtype="<u4", count=nwords, offset=pos).astype(np.uint32)
    pos += 4 * nwords
    octs = buf[pos : pos + noct]
    pos += noct
    stream = buf[pos : pos + ncore]
    pos += ncore
    raw = np.frombuffer(buf, dtype="<f4" if out32 else "<f8", count=nraw * 3, offset=pos).reshape(-1, 3)

    sp = 0
    if L:
        eq, oq, pq, per_laser, sp = _unpack_lasers(side, 0, L)
        el, off, ph = _dequantize_lasers(eq, oq, pq, daz)
        if np.abs(el).max() >= 90 or per_laser.sum() != nr:
            raise CodingError("bad laser table")
        counts = per_laser[np.argsort(-np.radians(el), kind="stable")]  # coding order
    elif nr:
        raise CodingError("ring points without lasers")
    else:
        counts = np.zeros(0, np.int64)
    out = np.empty((n, 3), dtype=np.float32 if out32 else np.float64)
    fr = lasers = None
    if L:
        fr = Frame(el, off, ph, (ta, tb), s_r, s_t, daz)
        lasers = np.argsort(-fr.el, kind="stable")
        ncol = np.ceil(2 * np.pi / daz)

    def ring_xyz(a, k, o, c, R, X, Y):
        """Check the decoded rings a … a + k − 1 (points from o on) and write their coordinates."""
        m = len(c)
        if not m:
            return
        if (c.max() >= ncol or R.min() < 0 or R.max() >= R_LIMIT or X.min() <= -R_LIMIT or X.max() >= R_LIMIT
                or Y.min() <= -R_LIMIT or Y.max() >= R_LIMIT):
            raise CodingError("decoded ring value out of range")
        if Rm is None:
            path.xyz(fr, counts[a:a + k], lasers[a:a + k], c, R, X, Y, out[o:o + m])
        else:  # sensor frame, then back into the cloud's: p = R^T p_s
            ps = np.empty((m, 3))
            path.xyz(fr, counts[a:a + k], lasers[a:a + k], c, R, X, Y, ps)
            out[o:o + m] = rotate(ps, Rm.T)

    if ver == 1:
        c, R, X, Y, gq, K = _decode_v1(side, sp, words, counts, dtyp, treset, ng, nraw, has_i)
        parts = [(c, R, X, Y, K[:len(c)] if has_i else None)]
        ring_xyz(0, L, 0, c, R, X, Y)
        krest = K[len(c):] if has_i else None
        kg = None
    else:
        t_F = []
        for k in (1, 2, 3):
            t, sp = Tables.read(side, sp, k)
            t_F.append(t)
        if sp != len(side):
            raise CodingError("trailing bytes in side section")
        if dtyp < 1 or treset < dtyp:
            raise CodingError("inconsistent header")
        oct_mode = bool(rest_mode & REST_OCTREE)
        parts, krest = _decode_segments(stream, seg_rings, seg_len, counts, dtyp, treset, has_i,
                                        nraw if oct_mode else ng + nraw, level, threads, ring_xyz)
        gq, kg = np.zeros((0, 3), np.int64), None
        if oct_mode:
            try:
                gq, kg = octree.decode(octs, ng, has_i)
            except (octree.OctreeError, ValueError) as exc:
                raise CodingError(f"octree: {exc}") from None
        elif ng:
            dec = Decoder(words)
            gq = fallback.decode(dec, ng, t_F)
            if not dec.done():
                raise CodingError("trailing data in the entropy stream")
        elif nwords:
            raise CodingError("entropy stream without fallback points")
    # intensity in output order: the ring segments', the octree's, the other points'
    ks = [q[4] for q in parts] + [kg, krest] if has_i else []
    if _value_crc([[q[i] for q in parts] for i in range(4)], gq, [k for k in ks if k is not None] if has_i else None) != vcrc:
        raise CodingError("decoded values fail their checksum")
    I = None
    if has_i:
        I = np.empty(n, np.float32)
        o = 0
        for k in ks:
            for a in range(0, len(k) if k is not None else 0, _CHUNK):  # in chunks: small temporaries
                kc = k[a:a + _CHUNK]
                I[o:o + len(kc)] = inten.from_ints(imode, iscale, ioff, kc, palette)
                o += len(kc)
    nr = sum(len(q[0]) for q in parts)
    del parts, ks, krest, kg  # the decoded integers, checked and used
    ring = None
    if nr:
        ring = np.full(n, -1, np.int16)
        ring[:nr] = np.repeat(lasers.astype(np.int16), counts)
    if ng:
        if gq.min() < 0 or gq.max() >= fallback.LIMIT:
            raise CodingError("decoded grid cell out of range")
        if rest_mode & REST_EXACT:
            out[nr : nr + ng] = _exact_xyz(gq, qv, np.array([ox, oy, oz]), kmin, out.dtype)
        else:
            out[nr : nr + ng] = fallback.cells_xyz(gq, s_f, np.array([ox, oy, oz]))
    out[nr + ng :] = raw
    flat = out.reshape(-1)
    if not all(np.isfinite(flat[a:a + 3 * _CHUNK]).all() for a in range(0, len(flat), 3 * _CHUNK)):
        raise CodingError("decoded point not finite")
    info = {"ring_coded": nr, "fallback": ng, "raw": nraw, "lasers": L, "max_error": e, "level": level}
    if ring is not None:
        info["ring"] = ring
    return out, I, info


def _decode_segments(stream, seg_rings, seg_len, counts, dtyp, treset, has_i, nrest, level, threads, ring_xyz):
    """([(c, R, X, Y, K) per ring segment], the other points' intensity or None): the last
    segment's stream also holds the other points' intensity. Each segment's job also writes its
    coordinates (``ring_xyz(first ring, rings, first point, c, R, X, Y)``)."""
    jobs, a, p, o = [], 0, 0, 0
    for s, (k, m) in enumerate(zip(seg_rings, seg_len)):
        last = s == len(seg_rings) - 1
        jobs.append((stream[p:p + m], counts[a:a + k], nrest if last else 0, a, k, o))
        a, p, o = a + k, p + m, o + int(counts[a:a + k].sum())

    def one(j):
        try:
            q = core.decode(j[0], j[1], dtyp, treset, has_i, j[2], level=level)
        except core.CoreError as exc:
            raise CodingError(str(exc)) from None
        ring_xyz(j[3], j[4], j[5], *q[:4])
        return q

    parts = _run(one, jobs, threads)
    return [tuple(q[:4]) + ((q[4] if has_i else None),) for q in parts], (parts[-1][5] if has_i else None)


def _decode_v1(side, sp, words, counts, dtyp, treset, ng, nraw, has_i):
    """Version 1 payloads: static token tables per context class and one ANS stream."""
    nr = int(counts.sum())
    tabs = []
    for K in (1, N_RCTX, N_OCTX, N_OCTX, 1, 2, 3) + ((inten.N_ICTX,) if has_i else ()):
        t, sp = Tables.read(side, sp, K)
        tabs.append(t)
    if sp != len(side):
        raise CodingError("trailing bytes in side section")
    t_dc, t_R, t_X, t_Y = tabs[:4]
    t_F = tabs[4:7]
    dec = Decoder(words)

    # ---- rings
    lay = RingLayout(counts)
    first = np.zeros(nr, bool)
    first[lay.start[:-1][counts > 0]] = True
    dc = dec.values(nr, t_dc)
    if nr and dc.min() < 0:
        raise CodingError("negative column step")
    reset_c = first
    c = _segcumsum(dc, reset_c) if nr else dc
    R = np.zeros(nr, np.int64)
    eR = np.zeros(nr, np.int64)
    if nr and c.max() >= (1 << 31):
        raise CodingError("decoded column out of range")
    jref = reference_index(lay, c) if nr else np.zeros(0, np.int64)
    hasB = jref >= 0
    jr0 = np.maximum(jref, 0)
    B = np.zeros(nr, np.int64)
    reset = np.zeros(nr, bool)
    for s0, s1 in lay.steps:
        lo, hi = lay.start[s0], lay.start[s1]
        if lo == hi:
            continue
        B[lo:hi] = np.where(hasB[lo:hi], R[jr0[lo:hi]], 0)
        rs, cx = range_contexts(dc[lo:hi], B[lo:hi], hasB[lo:hi], first[lo:hi], treset, dtyp)
        e_ = dec.values(cx, t_R)
        R[lo:hi] = _segcumsum(e_ + np.where(rs, B[lo:hi], 0), rs)
        eR[lo:hi] = e_
        reset[lo:hi] = rs
    octx = offset_contexts(eR, reset, R)
    lr = np.maximum.accumulate(np.where(reset, np.arange(nr), 0)) if nr else None
    X = _segcumsum(dec.values(octx, t_X), reset, lr) if nr else np.zeros(0, np.int64)
    Y = _segcumsum(dec.values(octx, t_Y), reset, lr) if nr else np.zeros(0, np.int64)
    gq = fallback.decode(dec, ng, t_F) if ng else np.zeros((0, 3), np.int64)
    K = None
    if has_i:
        lift = inten.Lifting(first, ng + nraw)
        K = lift.decode(lambda cx: dec.values(cx, tabs[-1]), (np.minimum(lg(eR), 3) + 4 * reset)[lift.even])
    if not dec.done():
        raise CodingError("trailing data in the entropy stream")
    return c, R, X, Y, gq, K
