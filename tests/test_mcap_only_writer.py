"""Logs written by scripts that follow datasets/README.md using only the mcap library (and the
standard library) are read correctly: the schema documentation is enough to write a valid log."""

import json
import math
import struct

import numpy as np

from workbench.ingest import read_run


def signal(k):
    t = k * 0.002
    return t, 2.0 * math.sin(3.0 * t), 2.0 * math.sin(3.0 * t - 0.01), -1.5 * t, -1.5 * t + 0.001


def test_per_sample_json_log(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "hand.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("feedrate_twin.run", {"ts_s": "0.002", "scenario": "air", "tool": "none"})
        schema = w.register_schema("Controller", "jsonschema", json.dumps({"type": "object"}).encode())
        ch = w.register_channel(
            "/controller", "json", schema, metadata={"unit.x_c": "mm", "unit.x_enc": "um", "unit.y_c": "mm", "unit.y_enc": "mm"}
        )
        acc_schema = w.register_schema("Accel", "jsonschema", json.dumps({"type": "object"}).encode())
        acc = w.register_channel("/accel", "json", acc_schema, metadata={"unit.accel_x": "g", "unit.accel_y": "g"})
        for k in range(1000):
            t, xc, xe, yc, ye = signal(k)
            msg = {"t": t, "x_c": xc, "x_enc": xe * 1000.0, "y_c": yc, "y_enc": ye}
            w.add_message(ch, log_time=round(t * 1e9), publish_time=round(t * 1e9), data=json.dumps(msg).encode())
        for i in range(4000):  # accelerometer at 2 kHz, no "t": log_time is the stamp
            t_ns = 1_000_000 + i * 500_000
            msg = {"accel_x": 0.1 * math.sin(i / 100.0), "accel_y": 0.0}
            w.add_message(acc, log_time=t_ns, publish_time=t_ns, data=json.dumps(msg).encode())
        w.finish()

    run = read_run(path)
    assert run.meta.ts == 0.002 and run.meta.scenario == "air" and run.meta.tool == "none"
    assert run.t_s.size == 1000 and run.t_s[1] == 0.002
    k = np.arange(1000)
    np.testing.assert_allclose(run.command_mm["x"], 2.0 * np.sin(3.0 * k * 0.002), rtol=1e-14, atol=1e-15)  # math.sin vs np.sin
    np.testing.assert_allclose(run.encoder_mm["x"], 2.0 * np.sin(3.0 * k * 0.002 - 0.01), rtol=1e-13, atol=1e-15)  # um -> mm
    assert run.units["x_enc"] == "um" and run.units["accel_x"] == "g"
    np.testing.assert_allclose(run.accel_t_dev_s, 1e-3 + np.arange(4000) * 5e-4, rtol=0, atol=1e-12)
    np.testing.assert_allclose(run.accel_m_s2["x"], 0.1 * np.sin(np.arange(4000) / 100.0) * 9.80665, rtol=1e-14, atol=1e-16)
    assert run.desired_mm == {} and run.spindle_rpm is None


def test_block_ros1_log(tmp_path):
    """Block encoding written with struct: t0 + (index0 + i) * period, and explicit stamps in one block."""
    from mcap.writer import Writer

    fields = ["x_c", "x_enc", "y_c", "y_enc", "spindle"]
    schema_text = "float64 t0\nfloat64 period\nuint64 index0\nfloat64[] t\n" + "".join(f"float64[] {n}\n" for n in fields)
    path = tmp_path / "block.mcap"
    n_total, n_block = 1000, 300
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("feedrate_twin.run", {"ts_s": "0.002", "scenario": "machining", "spindle_rpm": "7000"})
        sid = w.register_schema("ControllerBlock", "ros1msg", schema_text.encode())
        units = {"unit.x_c": "mm", "unit.x_enc": "mm", "unit.y_c": "mm", "unit.y_enc": "mm", "unit.spindle": "hz"}
        ch = w.register_channel("/controller", "ros1", sid, metadata=units)
        for start in range(0, n_total, n_block):
            ks = range(start, min(start + n_block, n_total))
            rows = [signal(k) for k in ks]
            explicit = start == 600  # this block carries its own stamps
            payload = struct.pack("<ddQ", 0.0, 0.002, start)
            stamps = [r[0] for r in rows] if explicit else []
            payload += struct.pack("<I", len(stamps)) + struct.pack(f"<{len(stamps)}d", *stamps)
            for j in range(4):
                col = [r[j + 1] for r in rows]
                payload += struct.pack("<I", len(col)) + struct.pack(f"<{len(col)}d", *col)
            payload += struct.pack("<I", len(rows)) + struct.pack(f"<{len(rows)}d", *([7000 / 60.0] * len(rows)))
            t0_ns = round(start * 0.002 * 1e9)
            w.add_message(ch, log_time=t0_ns, publish_time=t0_ns, data=payload)
        w.finish()

    run = read_run(path)
    assert run.t_s.size == 1000 and not run.has_accel
    np.testing.assert_array_equal(run.t_s, np.arange(1000) * 0.002)
    np.testing.assert_allclose(run.command_mm["y"], -1.5 * np.arange(1000) * 0.002, rtol=0, atol=1e-15)
    np.testing.assert_allclose(run.spindle_rpm, 7000.0, rtol=1e-15)  # declared in hz
    assert run.meta.scenario == "machining" and run.meta.spindle_rpm == 7000
