"""The emulator's wire format against the SDK's own definitions, fault specs, sample checks."""
import math

import numpy as np
import pytest

from cell.core.errors import UsageError
from cell.emulator import protocol as P
from cell.emulator.faults import parse_fault
from cell.emulator.recording import Recording


def test_reports_parse_with_the_sdks_own_structures():
    report = pytest.importorskip("xarm.x3.report")
    if not hasattr(report, "_Report30001DataStructure"):
        pytest.skip("this SDK (before 1.18) has no report structures to parse with")
    _Report30001DataStructure, _Report30002DataStructure = report._Report30001DataStructure, report._Report30002DataStructure
    q = [0.1, -0.2, 0.3, 1.4, -0.5, 0.6, -0.7]
    for size, cls in ((P.RICH_SIZE, _Report30002DataStructure), (P.NORMAL_SIZE, _Report30001DataStructure)):
        assert size == len(cls())                      # 587 and 145 bytes, as the SDK defines them
        pkt = P.report_packet(size, state=2, mode=1, cmdnum=5, joints=q, pose=[206, 0, 120.5, math.pi, 0, 0],
                              error=31, warn=11, collis_sens=4, tcp_offset=[0, 0, 172, 0, 0, 0],
                              tcp_load=[0.82, 0, 0, 48], joint_speeds=[0.5] * 7)
        r = cls()
        r.update(pkt)
        assert (r.data_size, r.state, r.mode, r.cmd_num, r.error_code, r.warn_code, r.collision_sens) == \
            (size, 2, 1, 5, 31, 11, 4)
        np.testing.assert_allclose(r.actual_joint_angle, q, atol=1e-6)
        np.testing.assert_allclose(r.tcp_offset, [0, 0, 172, 0, 0, 0], atol=1e-6)
        if size == P.RICH_SIZE:
            np.testing.assert_allclose(r.target_joint_speed, [0.5] * 7, atol=1e-6)


def test_zero_pose_matches_ufactorys_published_flange_position():
    from cell.emulator.controller import tcp_pose
    np.testing.assert_allclose(tcp_pose(np.zeros(7))[:3], [206.0, 0.0, 120.5], atol=1e-6)   # XARM7.md
    np.testing.assert_allclose(tcp_pose(np.zeros(7), [0, 0, 172, 0, 0, 0])[:3], [206.0, 0.0, 120.5 - 172], atol=1e-6)


def test_request_framing_round_trip():
    req = bytes([0, 7, 0, 2, 0, 2, P.SET_STATE, 0]) + bytes([0, 8, 0, 2, 0, 1, P.GET_STATE])
    tid, prot, fc, payload, rest = P.parse_request(req)
    assert (tid, prot, fc, payload) == (7, 2, P.SET_STATE, b"\0")
    tid, prot, fc, payload, rest = P.parse_request(rest)
    assert (tid, fc, payload, rest) == (8, P.GET_STATE, b"", b"")
    assert P.parse_request(req[:7]) is None
    resp = P.frame_response(9, 3, P.GET_STATE, P.FLAG_ERROR, b"\x04")
    assert resp == bytes([0, 9, 0, 3, 0, 3, P.GET_STATE, 0x40, 4])


def test_fault_specs():
    f = parse_fault("C31@0.5")
    assert (f.kind, f.code, f.at, f.sticky) == ("error", 31, 0.5, False)
    assert parse_fault("1@0!").sticky and parse_fault("W11@.2").kind == "warning"
    assert parse_fault("drop@1").kind == "drop" and parse_fault("stall@2.5").at == 2.5
    for bad in ("C99@1", "W1@1", "31", "C31@x", "drop@1!", "W11@1!", "C31@-1"):
        with pytest.raises(UsageError):
            parse_fault(bad)


def test_sample_checks_name_units_speed_and_limits():
    rec = Recording()
    q0 = np.array([-1.14, -0.11, 0.32, 1.62, 0.04, 1.72, -0.82])
    assert rec.check_servo(0.0, q0 + 0.005, q0, None) == []
    deg = rec.check_servo(0.01, np.degrees(q0), q0, 0.0)            # degrees sent as radians
    assert deg and deg[0].startswith("units") and "degrees" in deg[0]
    small = rec.check_servo(0.02, np.radians(q0), q0, 0.01)         # radians passed as degrees
    assert small and small[0].startswith("units") and "57.3" in small[0]
    jump = rec.check_servo(0.03, q0 + [0.2, 0, 0, 0, 0, 0, 0], q0, 0.02)   # 0.2 rad in one sample
    assert jump and jump[0].startswith("velocity: joint 1 jumps")
    rec2 = Recording()
    for k in range(6):                                              # 0.04 rad every 10 ms: 4 rad/s
        found = rec2.check_servo(k * 0.01, q0 + [0, 0, 0.04 * k, 0, 0, 0, 0], q0 + [0, 0, 0.04 * (k - 1), 0, 0, 0, 0],
                                 (k - 1) * 0.01 if k else None)
    assert found and found[0].startswith("velocity: joint 3 moves")
    rec3 = Recording()                                              # 1 rad/s, bunched in pairs: fine
    for k in range(20):
        t = (k // 2) * 0.02 + (k % 2) * 0.001
        assert rec3.check_servo(t, q0 + 0.01 * k, q0 + 0.01 * (k - 1), t - 0.01 if k else None) == []
    out = q0.copy()
    out[1] = 2.2                                                    # J2 upper limit 2.094
    assert any(p.startswith("position: joint 2") for p in rec.check_servo(5.0, out, out, None))
    assert rec.summary()["units"].startswith("units")


def test_a_fault_counted_from_a_release():
    f = parse_fault("C31@1.5/release2")
    assert (f.kind, f.code, f.at, f.release) == ("error", 31, 1.5, 2) and str(f) == "C31@1.5/release2"
    assert parse_fault("drop@1").release == 0
    with pytest.raises(UsageError):
        parse_fault("C31@1.5/release0")
