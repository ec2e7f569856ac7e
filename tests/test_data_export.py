"""Synthetic logs written in the Argoverse 2 layout read back through the AV2 adapter."""

from dataclasses import replace

import numpy as np

from uno.data import SyntheticConfig, SyntheticWorld
from uno.data.av2 import AV2_CATEGORIES, Av2Dataset, load_av2_log
from uno.data.synthetic.agents import CLASS_NAMES
from uno.data.synthetic.export import AV2_CATEGORY, write_av2_log

from test_data_commands import tool


def test_written_log_reads_back_as_the_synthetic_log(tmp_path):
    cfg = replace(SyntheticConfig.preset("small"), world=replace(SyntheticConfig.preset("small").world,
                                                                    duration_s=2.0))
    world = SyntheticWorld(3, cfg)
    folder = write_av2_log(world, tmp_path)
    got, want = load_av2_log(folder), world.log()
    np.testing.assert_array_equal(got.sweep_timestamps_ns, want.sweep_timestamps_ns)
    np.testing.assert_allclose(got.extrinsics, want.extrinsics, atol=1e-12)
    t = want.sweep_timestamps_ns[5] + 12_345_678
    np.testing.assert_allclose(got.poses.matrix(t), want.poses.matrix(t), atol=1e-9)
    for k in (0, 7, len(want) - 1):
        a, b = got.sweep(k), want.sweep(k)
        # float16 storage: each coordinate within half a float16 spacing of the rendered one.
        spacing = np.spacing(np.abs(b.points).astype(np.float16)).astype(np.float64)
        assert np.all(np.abs(a.points - b.points) <= spacing / 2 + 1e-7)
        np.testing.assert_array_equal(a.sensor, b.sensor)
        np.testing.assert_allclose(a.offset_s, b.offset_s, atol=1e-9)
    gb, wb = got.boxes, want.boxes
    np.testing.assert_allclose(gb.center, wb.center, atol=1e-9)
    np.testing.assert_allclose(gb.size, wb.size, atol=1e-9)
    np.testing.assert_allclose(np.cos(gb.yaw - wb.yaw), 1.0, atol=1e-12)
    assert [AV2_CATEGORIES[c] for c in gb.class_id] == [AV2_CATEGORY[CLASS_NAMES[c]] for c in wb.class_id]
    # Tracks keep their identity (the uuids are renumbered by the reader).
    pairs = set(zip(gb.track_id.tolist(), wb.track_id.tolist()))
    assert len(pairs) == len(set(gb.track_id.tolist())) == len(set(wb.track_id.tolist()))


def test_command_writes_logs_that_make_windows(tmp_path):
    tool("export_synthetic").main(["--out", str(tmp_path), "--preset", "small", "--logs", "1"])
    ds = Av2Dataset(tmp_path, SyntheticConfig.preset("small").window)
    assert len(ds) > 0 and len(ds[0]["rays_point"]) > 1000
