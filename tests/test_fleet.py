"""A mixed fleet on one peer: a VLP-16 robot (no latent: place codes only) and an HDL-64E robot
(RecNet latents + place codes) drive the same simulated town; each finds the other's places."""

from __future__ import annotations

import numpy as np
import pytest

from reccodec import api
from reccodec.serve.app import PeerConfig, ThreadedPeer
from reccodec.serve.client import Peer

SEED, DRIVE = 2, 240  # the drive closes its first loop at frame ~175
HDL = list(range(0, 60))  # the HDL-64E robot: the start of the drive
VLP = list(range(176, 216))  # the VLP-16 robot: the same streets on the next lap
NEAR_M = 3.0


def simulate_fleet(seed: int = SEED, drive: int = DRIVE, hdl=HDL, vlp=VLP):
    """Scans and poses (T_world_velo) of both robots, as ``reccodec sim --seed SEED --scans DRIVE``
    writes frames ``hdl`` with ``--sensor kitti-hdl64`` and frames ``vlp`` with ``--sensor vlp16``."""
    from reccodec.sim import Simulator, beam_model, build_scene, plan_trajectory

    scene = build_scene(seed)
    P = plan_trajectory(scene.layout, drive, seed).poses
    out = {}
    for sensor, idx in (("kitti-hdl64", hdl), ("vlp16", vlp)):
        sim = Simulator(scene, beam_model(sensor), nthreads=2)
        out[sensor] = [(i, sim.scan(P[i], np.random.default_rng([seed, 3, i]), P[i - 1] if i else None,
                                    P[i + 1] if i + 1 < drive else None), P[i]) for i in idx]
    return out


def compress_fleet(fleet) -> dict[str, list[bytes]]:
    """Each robot's scans with the default codec, the pose in each header."""
    return {sensor: [api.compress(pts, sensor=sensor, meta={"frame": i, "pose": pose.ravel().tolist()},
                                  source={"name": f"{sensor}-{i:06d}.bin"}) for i, pts, pose in scans]
            for sensor, scans in fleet.items()}


def recall(rows_per_query, ks=(1, 5)) -> dict[int, float]:
    """Share of queries with a result within NEAR_M among the first k of ``rows_per_query``."""
    return {k: float(np.mean([any(r["distance_m"] < NEAR_M for r in rows[:k]) for rows in rows_per_query]))
            for k in ks}


@pytest.fixture(scope="module")
def fleet_frames():
    fleet = simulate_fleet()
    xy = {s: np.array([pose[:2, 3] for _, _, pose in scans]) for s, scans in fleet.items()}
    return compress_fleet(fleet), xy


def test_cross_sensor_revisits_on_one_peer(tmp_path, fleet_frames):
    frames, xy = fleet_frames
    hdl, vlp = frames["kitti-hdl64"], frames["vlp16"]
    gap = np.linalg.norm(xy["kitti-hdl64"][:, None] - xy["vlp16"][None], axis=2)
    assert (gap.min(axis=0) < NEAR_M).mean() >= 0.9  # nearly every VLP-16 frame revisits an HDL-64E place
    path = str(tmp_path / "map.rec")
    cfg = PeerConfig(verify_workers=0)
    with ThreadedPeer(path, cfg) as p, Peer(p.url) as c:
        for f in hdl:
            c.post_frame(f)
        # VLP-16 queries (no latent) against the HDL-64E map: ranked by place code
        res = [c.query(f, k=5) for f in vlp]
        assert all(r["results"] and {x["by"] for x in r["results"]} == {"place"} for r in res)
        assert all(0.0 <= x["score"] <= 1.0 for r in res for x in r["results"])
        r_vlp = recall([r["results"] for r in res])
        assert r_vlp[1] >= 0.8 and r_vlp[5] >= 0.9, r_vlp  # measured: 1.0, 1.0
        assert all(r["results"][0]["codec"] for r in res)

        for f in vlp:
            c.post_frame(f)
        st = c.status()
        assert st["searchable"] == len(hdl) + len(vlp) and st["searchable_place_only"] == len(vlp)
        assert st["frames"] == len(hdl) + len(vlp)
        # a stored VLP-16 frame's query ranks every frame: the other VLP-16 frames and the HDL-64E ones
        n = len(hdl)
        mixed = [c._json("GET", f"/query?frame={n + j}&k=30") for j in range(len(vlp))]
        assert all(r["results"] and all(x["index"] != n + j for x in r["results"]) for j, r in enumerate(mixed))
        assert all(r["database"] == {"frames": n + len(vlp), "place_only": len(vlp)} for r in mixed)
        cross = [[x for x in r["results"] if x["index"] < n] for r in mixed]
        assert min(len(x) for x in cross) >= 5
        r_stored = recall(cross)
        assert r_stored[1] >= 0.8 and r_stored[5] >= 0.9, r_stored  # measured: 1.0, 1.0
        scores = [x["score"] for x in mixed[0]["results"]]
        assert scores == sorted(scores, reverse=True)
        # an HDL-64E query (latent + place) finds the VLP-16 robot's frames on the revisited streets
        revisit = np.flatnonzero(gap.min(axis=1) < NEAR_M).tolist()
        assert len(revisit) >= 20
        back = [c._json("GET", f"/query?frame={i}&k=40") for i in revisit]
        assert all({x["by"] for x in r["results"]} == {"latent+place", "place"} for r in back)
        assert all(x["by"] == ("place" if x["index"] >= n else "latent+place") for r in back for x in r["results"])
        r_back = recall([[x for x in r["results"] if x["index"] >= n] for r in back])
        assert r_back[5] >= 0.75, r_back  # measured: R@1 = R@5 = 1.0
        before = c._json("GET", f"/query?frame={n + 5}&k=10")["results"]

    # a restart on the same map indexes the place-only frames again
    with ThreadedPeer(path, cfg) as p, Peer(p.url) as c:
        st = c.status()
        assert st["searchable"] == len(hdl) + len(vlp) and st["searchable_place_only"] == len(vlp)
        again = c._json("GET", f"/query?frame={n + 5}&k=10")["results"]
        assert [(x["index"], x["score"], x["by"]) for x in again] == [(x["index"], x["score"], x["by"]) for x in before]
