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
from . import core, fallback, intensity as inten
from .coder import CodingError, Decoder, Encoder, Tables, unzigzag, zigzag
from .geometry import N_OCTX, N_RCTX, Frame, RingLayout, lg, offset_contexts, phases, range_contexts, reference_index
from ...sensor import LaserTable
from .ring import assign, azimuth_step

MAGIC = b"RPT"
VERSION = 2  # the writer's; version 1 payloads still decode
MARGIN = 0.98  # steps use 98 % of the error budget; float32 rounding and libm differences use the rest
MAX_POINTS = 1 << 26
R_LIMIT = 1 << 31
_HEAD = struct.Struct("<7d3d")


def steps(e: float, split: float = 1.5) -> tuple[float, float, float]:
    """(s_r, s_t, s_f) with s_r = split·s_t and s_r² + 2 s_t² = (2·MARGIN·e)²; s_f for the grid."""
    b = 2 * MARGIN * e
    s_t = b / np.sqrt(split * split + 2)
    return float(split * s_t), float(s_t), float(b / np.sqrt(3))


def _slack(p: np.ndarray, e: float) -> np.ndarray:
    """Per point: room for float32 rounding flips of its decoded coordinates (two ulps each)."""
    a = np.abs(p)
    m = np.maximum(np.maximum(a[:, 0], a[:, 1]), a[:, 2]) + e
    return 2.0 * np.sqrt(3) * np.spacing(m.astype(np.float32)).astype(np.float64)


def _dist(a, b):
    return np.sqrt(((a - b) ** 2).sum(axis=1))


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


def _value_crc(c, R, X, Y, gq, K) -> int:
    """CRC-32 of the decoded integers (int32 little-endian, decoding order): c, R, X, Y, grid cells, intensity."""
    crc = 0
    for a in (c, R, X, Y, gq.reshape(-1)) + ((K,) if K is not None else ()):
        crc = zlib.crc32(np.ascontiguousarray(a, dtype="<i4"), crc)
    return crc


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
) -> tuple[bytes, dict]:
    """Encode finite points; returns (payload, stats)."""
    p = np.asarray(xyz, dtype=np.float64)
    n = len(p)
    if n > MAX_POINTS:
        raise CodecError(f"too many points ({n}) for one frame")
    out32 = np.asarray(xyz).dtype != np.float64
    s_r, s_t, s_f = steps(max_error, split)
    lim = max_error - _slack(p, max_error) if out32 else np.full(n, max_error * (1 - 1e-9))
    phi = np.arctan2(p[:, 1], p[:, 0])

    # ---- rings
    L = 0
    fr = None
    rp = np.zeros(0, np.int64)
    c = R = X = Y = np.zeros(0, np.int64)
    if n >= 16:
        ring, tab, tilt = assign(p, table, ring_attr, phi=phi)
        if tab is not None:
            L = len(tab)
            # fitted floats the header carries are rounded to float32: their last float64 bits
            # differ between maths libraries, and the bitstream must not
            tilt = np.asarray(tilt, np.float64).astype(np.float32).astype(np.float64)
            daz = float(np.float32(np.radians(azimuth_step(p, ring, tab.azimuth_step, phi))))
            ph = phases(p, np.maximum(ring, 0), L, daz, phi)
            lq = _quantize_lasers(np.asarray(tab.elevations), tab.offset_array(), ph, daz)
            fr = Frame(*_dequantize_lasers(*lq, daz), tilt, s_r, s_t, daz)
            rp = np.flatnonzero(ring >= 0)
    if len(rp):
        if core.compiled():
            c, R, X, Y, err = core.quantize(fr, p, rp, ring, phi)
        else:
            c, R, X, Y, err = fr.quantize(p[rp], ring[rp])
        ok = (R < R_LIMIT) & (np.abs(X) < R_LIMIT) & (np.abs(Y) < R_LIMIT) & (err <= lim[rp])
        if not ok.all():
            keep = np.flatnonzero(ok)
            rp, c, R, X, Y = rp[keep], c[keep], R[keep], X[keep], Y[keep]
    taken = np.zeros(n, bool)
    taken[rp] = True
    rest = np.flatnonzero(~taken)

    # ---- fallback grid and raw
    origin = p[rest].min(axis=0) if len(rest) else np.zeros(3)
    gq, gok = fallback.grid(p[rest], s_f, origin)
    if len(rest):
        q = fallback.cells_xyz(gq, s_f, origin)
        if out32:
            q = q.astype(np.float32).astype(np.float64)
        gok &= _dist(q, p[rest].astype(np.float32).astype(np.float64) if out32 else p[rest]) <= lim[rest]
    gp, rawp = rest[gok], rest[~gok]
    gq = gq[gok]
    go = fallback.sort_order(gq)
    gp, gq = gp[go], gq[go]

    # ---- ring order
    if len(rp):
        el = np.asarray(fr.el)
        rank = np.empty(L, np.int64)
        rank[np.argsort(-el, kind="stable")] = np.arange(L)
        rk = rank[ring[rp]]
        key = (rk << 44) | (c << 24) | np.clip(Y + (1 << 23), 0, (1 << 24) - 1)
        o = np.argsort(key, kind="stable")
        rp, c, R, X, Y, rk = rp[o], c[o], R[o], X[o], Y[o], rk[o]
        counts = np.bincount(rk, minlength=L)
    else:
        counts = np.zeros(L, np.int64)
    first = np.zeros(len(rp), bool)
    first[(np.cumsum(counts) - counts)[counts > 0]] = True  # ring starts
    dc = c - np.concatenate([[0], c[:-1]])
    dc[first] = c[first]
    pos_dc = dc[~first]
    dtyp = int(median_int(pos_dc)) if len(pos_dc) else 1
    dtyp = max(dtyp, 1)
    treset = 4 * dtyp

    # ---- intensity (output order: ring, grid, raw)
    order = np.concatenate([rp, gp, rawp])
    has_i = intensity is not None
    K = None
    if has_i:
        imode, iscale, ioff, K = inten.to_ints(np.asarray(intensity)[order] if n else np.zeros(0), intensity_bits)
    nr = len(rp)
    stream = core.encode(counts, dtyp, treset, c, R, X, Y, K[:nr] if has_i else None, K[nr:] if has_i else None)

    t_F = fallback.fit_tables(gq)
    enc = Encoder()
    fallback.encode(enc, gq, t_F)
    words = enc.finish().astype("<u4").tobytes() if len(gq) else b""

    # ---- side section (zstd): laser table, fallback model tables
    side = bytearray()
    if L:
        side += _pack_lasers(*lq, np.bincount(ring[rp], minlength=L))  # counts per laser, table order
    for t in t_F:
        side += t.to_bytes()
    zside = zstandard.ZstdCompressor(level=19).compress(bytes(side))

    raw = p[rawp].astype("<f4" if out32 else "<f8").tobytes()
    flags = (1 if has_i else 0) | (0 if out32 else 2)
    head = bytearray(MAGIC + bytes([VERSION, flags]))
    for v in (n, nr, len(gp), len(rawp), L, dtyp, treset, len(zside), len(words) // 4, len(stream)):
        head += write_varint(int(v))
    tilt = fr.tilt if fr is not None else np.zeros(2)
    daz = fr.daz if fr is not None else 0.0
    head += _HEAD.pack(max_error, s_r, s_t, s_f, daz, float(tilt[0]), float(tilt[1]), *[float(v) for v in origin])
    if has_i:
        head += struct.pack("<Bdd", imode, iscale, ioff)
    head += struct.pack("<I", _value_crc(c, R, X, Y, gq, K))
    body = bytes(head) + zside + words + stream + raw
    blob = body + struct.pack("<I", zlib.crc32(body))
    stats = {"points": n, "ring_coded": int(nr), "fallback": int(len(gp)), "raw": int(len(rawp)), "lasers": L,
             "intensity_lossy": bool(has_i and imode == inten.LOSSY)}
    return blob, stats


# =========================================================================== decoder


def decode(blob: bytes) -> tuple[np.ndarray, np.ndarray | None, dict]:
    """(xyz N×3 float32 or float64, intensity float32 or None, info)."""
    try:
        with np.errstate(all="ignore"):
            return _decode(bytes(blob))
    except (KeyboardInterrupt, SystemExit, MemoryError):
        raise
    except CodecError:
        raise
    except CodingError as exc:
        raise CodecError(f"corrupt points payload: {exc}") from None
    except BaseException as exc:  # constriction, zstd or numpy choking on garbage
        raise CodecError(f"corrupt points payload ({type(exc).__name__})") from None


def _decode(buf: bytes):
    if len(buf) < 9 or buf[:3] != MAGIC:
        raise CodingError("bad magic")
    ver = buf[3]
    if ver not in (1, 2):
        raise CodingError(f"unsupported version {ver}")
    if zlib.crc32(buf[:-4]) != struct.unpack_from("<I", buf, len(buf) - 4)[0]:
        raise CodingError("checksum mismatch")
    flags = buf[4]
    if flags & ~3:
        raise CodingError("reserved flag bits set")
    has_i, out32 = bool(flags & 1), not flags & 2
    pos = 5
    vals = []
    for _ in range(9 if ver == 1 else 10):
        v, pos = read_varint(buf, pos, error=CodingError)
        vals.append(v)
    n, nr, ng, nraw, L, dtyp, treset, nside, nwords = vals[:9]
    ncore = vals[9] if ver == 2 else 0
    if n > MAX_POINTS or nr + ng + nraw != n or L > 1024 or treset > 1 << 20:
        raise CodingError("inconsistent header")
    if pos + _HEAD.size > len(buf):
        raise CodingError("truncated header")
    e, s_r, s_t, s_f, daz, ta, tb, ox, oy, oz = _HEAD.unpack_from(buf, pos)
    pos += _HEAD.size
    if not all(np.isfinite([e, s_r, s_t, s_f, daz, ta, tb, ox, oy, oz])) or min(s_r, s_t, s_f) <= 0:
        raise CodingError("bad geometry constants")
    if L and not (1e-6 < daz <= 0.2):
        raise CodingError("bad azimuth step")
    if has_i:
        if pos + 17 > len(buf):
            raise CodingError("truncated header")
        imode, iscale, ioff = struct.unpack_from("<Bdd", buf, pos)
        pos += 17
        if imode not in (1, 2, 3) or not (np.isfinite(iscale) and np.isfinite(ioff)):
            raise CodingError("bad intensity mode")
    if pos + 4 > len(buf):
        raise CodingError("truncated header")
    (vcrc,) = struct.unpack_from("<I", buf, pos)
    pos += 4
    rawsize = nraw * 3 * (4 if out32 else 8)
    if pos + nside + 4 * nwords + ncore + rawsize + 4 != len(buf):
        raise CodingError("payload length does not match its header")
    side = zstandard.ZstdDecompressor().decompress(buf[pos : pos + nside], max_output_size=1 << 22)
    pos += nside
    words = np.frombuffer(buf, dtype="<u4", count=nwords, offset=pos).astype(np.uint32)
    pos += 4 * nwords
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
    if ver == 1:
        c, R, X, Y, gq, K = _decode_v1(side, sp, words, counts, dtyp, treset, ng, nraw, has_i)
    else:
        t_F = []
        for k in (1, 2, 3):
            t, sp = Tables.read(side, sp, k)
            t_F.append(t)
        if sp != len(side):
            raise CodingError("trailing bytes in side section")
        if dtyp < 1 or treset < dtyp:
            raise CodingError("inconsistent header")
        try:
            c, R, X, Y, K, Kr = core.decode(stream, counts, dtyp, treset, has_i, ng + nraw)
        except core.CoreError as exc:
            raise CodingError(str(exc)) from None
        if has_i:
            K = np.concatenate([K, Kr])
        gq = np.zeros((0, 3), np.int64)
        if ng:
            dec = Decoder(words)
            gq = fallback.decode(dec, ng, t_F)
            if not dec.done():
                raise CodingError("trailing data in the entropy stream")
        elif nwords:
            raise CodingError("entropy stream without fallback points")
    if _value_crc(c, R, X, Y, gq, K if has_i else None) != vcrc:
        raise CodingError("decoded values fail their checksum")
    I = inten.from_ints(imode, iscale, ioff, K) if has_i else None
    nr = len(c)
    out = np.empty((n, 3), dtype=np.float32 if out32 else np.float64)
    if nr:
        if c.max() >= np.ceil(2 * np.pi / daz) or R.min() < 0 or R.max() >= R_LIMIT or np.abs(X).max() >= R_LIMIT or np.abs(Y).max() >= R_LIMIT:
            raise CodingError("decoded ring value out of range")
        fr = Frame(el, off, ph, (ta, tb), s_r, s_t, daz)
        lasers = np.argsort(-fr.el, kind="stable")
        ringid = np.repeat(lasers, counts)
        if core.compiled():
            core.xyz(fr, counts, lasers, c, R, X, Y, out[:nr])
        else:
            out[:nr] = fr.xyz(ringid, c, R, X, Y)
    if ng:
        if gq.min() < 0 or gq.max() >= fallback.LIMIT:
            raise CodingError("decoded grid cell out of range")
        out[nr : nr + ng] = fallback.cells_xyz(gq, s_f, np.array([ox, oy, oz]))
    out[nr + ng :] = raw
    if not np.isfinite(out).all():
        raise CodingError("decoded point not finite")
    info = {"ring_coded": nr, "fallback": ng, "raw": nraw, "lasers": L, "max_error": e}
    if nr:
        info["ring"] = np.concatenate([ringid, np.full(ng + nraw, -1)])
    return out, I, info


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
