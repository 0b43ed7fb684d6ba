"""The package layout: the tree matches docs/ARCHITECTURE.md, one reader, the cloud-level codec interface."""

import re
from pathlib import Path

import numpy as np
import pytest

from reccodec import api
from reccodec.cloud import Cloud
from reccodec.codecs import codec_class, codec_ids
from reccodec.codecs.base import Codec, ImageCodec
from reccodec.container import RecFile

ROOT = Path(__file__).resolve().parents[1]


def test_architecture_doc_matches_tree():
    doc = (ROOT / "docs" / "ARCHITECTURE.md").read_text()
    named = set(re.findall(r"`(reccodec/[\w/]+(?:\.py)?)`", doc))
    assert named, "ARCHITECTURE.md names no paths"
    for rel in named:
        assert (ROOT / rel).exists(), f"ARCHITECTURE.md names {rel}, which does not exist"
    for init in (ROOT / "reccodec").rglob("__init__.py"):
        pkg = init.parent.relative_to(ROOT).as_posix()
        if pkg == "reccodec":
            continue
        assert f"`{pkg}/`" in doc, f"{pkg}/ is not described in ARCHITECTURE.md"


def test_top_level_stays_small():
    mods = [p for p in (ROOT / "reccodec").glob("*.py")]
    assert len(mods) <= 9, sorted(p.name for p in mods)
    for p in list((ROOT / "reccodec").rglob("*.py")) + list((ROOT / "formats").glob("*.py")) + list((ROOT / "cli").glob("*.py")):
        assert len(p.read_text().splitlines()) <= 800, f"{p} is over 800 lines"


def test_one_reader():
    import reccodec.batch as batch
    import reccodec.container as container

    assert not hasattr(batch, "Archive") and not hasattr(container, "Archive")
    assert batch.RecFile is container.RecFile


def test_codecs_implement_the_cloud_interface(kitti_path):
    from reccodec.formats import read_points

    src = read_points(kitti_path)
    for cid in ("range", "recnet"):
        cls = codec_class(cid)
        assert issubclass(cls, Codec) and issubclass(cls, ImageCodec)
    assert {"range", "recnet"} <= set(codec_ids())
    data = api.compress(Cloud(src.xyz, src.intensity), codec="range", sensor="kitti-hdl64", latent=False)
    cloud = api.decompress(data)
    header = cloud.header
    byframe = api.decompress(__import__("reccodec").container.unpack_frame(data)[0])  # a Frame decodes alike
    pts, header2 = byframe.xyz, byframe.header
    assert isinstance(cloud, Cloud) and cloud.sensor.name == "kitti-hdl64"
    np.testing.assert_array_equal(cloud.xyz, pts)
    assert header == header2 and len(pts) == header["stats"]["kept"] > 40000


def test_compress_checks_attribute_lengths():
    from reccodec.errors import InputError

    xyz = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32) * 10
    with pytest.raises(InputError, match="intensity"):
        api.compress(xyz, codec="range", sensor="kitti-hdl64", intensity=np.zeros(99))
    with pytest.raises(InputError, match="ring"):
        api.compress(xyz, codec="range", sensor="kitti-hdl64", attrs={"ring": np.zeros((100, 2))})


def test_reader_recovers_an_archive_without_index(tmp_path, kitti_path):
    from reccodec.container import ArchiveWriter
    from reccodec.errors import ContainerError
    from reccodec.formats import read_points

    xyz = read_points(kitti_path).xyz[::20]
    frames = [api.compress(xyz + i, codec="range", sensor="kitti-hdl64", latent=False) for i in range(3)]
    path = tmp_path / "a.rec"
    with open(path, "wb") as f:
        w = ArchiveWriter(f)
        for r in frames:
            fr, _ = __import__("reccodec").container.unpack_frame(r)
            w.add(fr.header, fr.payload)
        w.close()
    with RecFile.open(path) as rf:
        assert rf.indexed and rf.archive and len(rf) == 3
        assert np.allclose(api.decompress(rf.read_frame(2)).xyz, api.decompress(frames[2]).xyz)
    torn = path.read_bytes()[:-30]  # footer gone: an interrupted write
    (tmp_path / "b.rec").write_bytes(torn)
    with pytest.raises(ContainerError):
        RecFile.open(tmp_path / "b.rec")
    with RecFile.open(tmp_path / "b.rec", recover=True) as rf:
        assert not rf.indexed and len(rf) == 3 and rf.problem
        assert rf.check(1) == "ok"
