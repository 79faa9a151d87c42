#!/usr/bin/env python3
"""Independent check of the controller's MAVLink 2 byte stream with pymavlink.

Usage: pymavlink_check.py CONTROLLER_BYTES EXPECTED_JSON TELEMETRY_OUT

Decodes CONTROLLER_BYTES, checks message ids, CRCs (recomputed with pymavlink's x25crc and the
message CRC_EXTRA) and field values against EXPECTED_JSON, then writes autopilot telemetry
(HEARTBEAT, ATTITUDE, GLOBAL_POSITION_INT, COMMAND_ACK, plus a corrupt frame and a frame with an
unknown enum value) to TELEMETRY_OUT for the Rust decoder. Exit status 0 = all checks passed.
"""
import json
import math
import sys

try:
    from pymavlink.dialects.v20 import common as mavlink2
    from pymavlink.generator.mavcrc import x25crc
except ImportError:
    print("pymavlink is missing: pip install pymavlink", file=sys.stderr)
    sys.exit(3)


def fail(message):
    print("FAIL: " + message, file=sys.stderr)
    sys.exit(1)


def close(a, b, tolerance=1e-5):
    return abs(a - b) <= tolerance


def main():
    controller_path, expected_path, telemetry_path = sys.argv[1:4]
    data = open(controller_path, "rb").read()
    expected = json.load(open(expected_path))

    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    messages = []
    for i in range(len(data)):
        out = parser.parse_char(data[i:i + 1])
        if out is not None:
            messages.append(out)
    bad = [m for m in messages if m.get_type() == "BAD_DATA"]
    if bad:
        fail("pymavlink found %d bad frames" % len(bad))
    if not messages:
        fail("no messages decoded")

    # Recompute every CRC independently from the raw frame.
    for m in messages:
        buf = m.get_msgbuf()
        if buf[0] != 0xFD:
            fail("not a MAVLink 2 frame: 0x%02x" % buf[0])
        payload_length = buf[1]
        crc = x25crc(buf[1:10 + payload_length])
        crc.accumulate(bytes([mavlink2.mavlink_map[m.get_msgId()].crc_extra]))
        wire = buf[10 + payload_length] | (buf[11 + payload_length] << 8)
        if crc.crc != wire:
            fail("CRC mismatch for %s" % m.get_type())
        if m.get_srcSystem() != expected["system_id"] or m.get_srcComponent() != expected["component_id"]:
            fail("wrong source %d/%d" % (m.get_srcSystem(), m.get_srcComponent()))

    by_type = {}
    for m in messages:
        by_type.setdefault(m.get_type(), []).append(m)

    heartbeats = by_type.get("HEARTBEAT", [])
    if len(heartbeats) != expected["heartbeats"]:
        fail("expected %d heartbeats, got %d" % (expected["heartbeats"], len(heartbeats)))
    for h in heartbeats:
        if h.get_msgId() != 0 or h.type != mavlink2.MAV_TYPE_ONBOARD_CONTROLLER:
            fail("heartbeat type %d" % h.type)

    setpoints = by_type.get("SET_ATTITUDE_TARGET", [])
    if len(setpoints) != expected["attitude_targets"]:
        fail("expected %d SET_ATTITUDE_TARGET, got %d" % (expected["attitude_targets"], len(setpoints)))
    s = setpoints[0]
    if s.get_msgId() != 82:
        fail("SET_ATTITUDE_TARGET id %d" % s.get_msgId())
    want = expected["attitude_target"]
    for field in ("body_roll_rate", "body_pitch_rate", "body_yaw_rate", "thrust"):
        if not close(getattr(s, field), want[field]):
            fail("%s = %r, expected %r" % (field, getattr(s, field), want[field]))
    if s.type_mask != mavlink2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
        fail("type_mask %d" % s.type_mask)
    if s.target_system != 1 or s.target_component != 1:
        fail("target %d/%d" % (s.target_system, s.target_component))
    if not close(sum(c * c for c in s.q), 1.0):
        fail("attitude quaternion not unit: %r" % (s.q,))

    positions = by_type.get("SET_POSITION_TARGET_LOCAL_NED", [])
    if len(positions) != 1:
        fail("expected one SET_POSITION_TARGET_LOCAL_NED, got %d" % len(positions))
    p = positions[0]
    if p.get_msgId() != 84 or p.coordinate_frame != mavlink2.MAV_FRAME_LOCAL_NED:
        fail("position target id/frame")
    for field, value in expected["position_target"].items():
        if not close(getattr(p, field), value):
            fail("%s = %r, expected %r" % (field, getattr(p, field), value))

    commands = by_type.get("COMMAND_LONG", [])
    if len(commands) != 1 or commands[0].command != mavlink2.MAV_CMD_DO_SET_MODE:
        fail("expected one DO_SET_MODE, got %r" % [c.command for c in commands])
    c = commands[0]
    if c.get_msgId() != 76 or c.param1 != 1.0 or c.param2 != 6.0:
        fail("DO_SET_MODE params %r %r" % (c.param1, c.param2))
    # More than one second of set-points before the mode request.
    index = messages.index(c)
    before = [m for m in messages[:index] if m.get_type() == "SET_ATTITUDE_TARGET"]
    if before[-1].time_boot_ms - before[0].time_boot_ms <= 1000:
        fail("OFFBOARD requested after only %d ms of set-points" % (before[-1].time_boot_ms - before[0].time_boot_ms))

    # Telemetry from the autopilot (system 1, component 1).
    autopilot = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    t = expected["telemetry"]
    out = bytearray()
    out += b"\x00\x13garbage\xfd\x09"
    out += autopilot.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4,
                                      mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink2.MAV_MODE_FLAG_SAFETY_ARMED,
                                      6 << 16, mavlink2.MAV_STATE_ACTIVE, 3).pack(autopilot)
    # Unknown MAV_TYPE value 250: valid CRC, rust-mavlink 0.21 reports a parse error.
    out += autopilot.heartbeat_encode(250, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, mavlink2.MAV_STATE_ACTIVE, 3).pack(autopilot)
    attitude = autopilot.attitude_encode(1000, *t["attitude_rpy"], *t["rates_frd"]).pack(autopilot)
    corrupt = bytearray(attitude)
    corrupt[12] ^= 0x55
    out += corrupt
    out += attitude
    out += autopilot.global_position_int_encode(1000, t["lat_e7"], t["lon_e7"], t["alt_mm"], 0,
                                                *t["velocity_ned_cm_s"], 0).pack(autopilot)
    out += autopilot.command_ack_encode(mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_RESULT_ACCEPTED).pack(autopilot)
    open(telemetry_path, "wb").write(bytes(out))
    print("pymavlink: %d messages checked" % len(messages))


if __name__ == "__main__":
    main()
