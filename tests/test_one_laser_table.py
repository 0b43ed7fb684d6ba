"""One laser table for the sensor, the simulator and the points codec."""

import importlib
import inspect
import pkgutil

import numpy as np
import pytest

import reccodec
from reccodec import sensor, sim
from reccodec.codecs import points
from reccodec.codecs.points import ring
from reccodec.errors import CodecError, SensorError
from reccodec.sensor import LaserTable, LaserTableError


def test_exactly_one_laser_table_class():
    with pytest.raises(ImportError):
        importlib.import_module("reccodec.codecs.points.laser")
    assert points.LaserTable is sensor.LaserTable is LaserTable
    found = set()
    for mod in pkgutil.walk_packages(reccodec.__path__, "reccodec."):
        if not mod.name.startswith(("reccodec.sensor", "reccodec.codecs.points", "reccodec.codecs.range", "reccodec.sim")):
            continue
        m = importlib.import_module(mod.name)
        found |= {obj for _, obj in inspect.getmembers(m, inspect.isclass) if obj.__name__ == "LaserTable"}
    assert found == {LaserTable}


def test_codec_tables_are_the_sensors():
    assert ring.table_for(np.zeros((0, 3)), sensor.get_sensor("kitti-hdl64")) is sensor.HDL64E_TABLE
    assert ring.table_for(np.zeros((0, 3)), "vlp16") is sensor.PRESETS["vlp16"].lasers
    b = sim.beam_model("vlp16")
    t = sensor.PRESETS["vlp16"].lasers
    assert b.elevations == t.elevations and b.azimuth_steps == t.columns


def test_table_errors_are_sensor_and_codec_errors():
    for bad in (((95.0,), None, 0.1), ((1.0, 0.0), (0.1,), 0.2), ((0.0, 1.0), None, 0.2)):
        with pytest.raises(LaserTableError) as e:
            LaserTable(*bad)
        assert isinstance(e.value, SensorError) and isinstance(e.value, CodecError)


def test_unordered_tables_for_the_codec():
    t = LaserTable((-1.0, 2.0, 0.5), (0.0, 0.1, 0.0), 0.1, ordered=False)
    assert t == LaserTable.from_dict(t.to_dict(), ordered=False)
    assert t.edges == (2.75, -1.75) and t.spacing().tolist() == [1.5, 1.5, 1.5]
    a = t.assign(np.array([[10.0, 0.0, 10 * np.tan(np.radians(2.0)) + 0.1], [10.0, 0.0, -10 * np.tan(np.radians(1.0))]]))
    assert a.row.tolist() == [1, 0]
    with pytest.raises(SensorError):
        sensor.Sensor("auto", 3.0, -2.0, 3, 100, lasers=t, laser_rows=True)
