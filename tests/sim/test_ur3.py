"""UR3 model: pybullet kinematics against the official DH table, data-sheet limits, tool links."""

import math

import numpy as np
import pybullet as pb
import pytest

from sim.ur3 import (
    EFFORT_LIMITS_NM,
    JOINT_NAMES,
    SPEED_LIMITS_RAD_S,
    T_flange_probe,
    dh_forward_kinematics,
    link_pose,
    load_ur3,
    ur3_urdf_text,
)


@pytest.fixture(scope="module")
def arm():
    client = pb.connect(pb.DIRECT)
    yield client, load_ur3(client)
    pb.disconnect(client)


def _set(client, handles, q):
    for j, qi in zip(handles.joints, q, strict=True):
        pb.resetJointState(handles.body, j, float(qi), physicsClientId=client)


def test_pybullet_fk_matches_official_dh(arm):
    client, h = arm
    rng = np.random.default_rng(1)
    for q in [np.zeros(6), *rng.uniform(-math.pi, math.pi, size=(20, 6))]:
        _set(client, h, q)
        T_pb = link_pose(client, h.body, h.flange_link)
        np.testing.assert_allclose(T_pb, dh_forward_kinematics(q), atol=1e-6)


def test_zero_pose_matches_ur3_dh_numbers():
    # all joints at zero: arm stretched along -x of the base, flange at the DH offsets
    T = dh_forward_kinematics(np.zeros(6))
    np.testing.assert_allclose(
        T[:3, 3], [-0.24365 - 0.21325, -(0.11235 + 0.0819), 0.1519 - 0.08535], atol=1e-9
    )


def test_probe_frame_is_flange_times_T_flange_probe(arm):
    client, h = arm
    q = np.array([1.9, -1.6, -2.0, -1.1, 1.57, 0.4])
    _set(client, h, q)
    T_flange = link_pose(client, h.body, h.flange_link)
    T_probe = link_pose(client, h.body, h.probe_link)
    np.testing.assert_allclose(T_probe, T_flange @ T_flange_probe, atol=1e-6)
    assert T_flange_probe[2, 3] == pytest.approx(0.15)  # 30 mm F/T sensor + 120 mm probe


def test_data_sheet_limits_replace_the_urdf_ones(arm):
    client, h = arm
    for j, name, effort, speed in zip(
        h.joints, JOINT_NAMES, EFFORT_LIMITS_NM, SPEED_LIMITS_RAD_S, strict=True
    ):
        info = pb.getJointInfo(h.body, j, physicsClientId=client)
        assert info[1].decode() == name
        assert info[10] == pytest.approx(effort)
        assert info[11] == pytest.approx(speed, rel=1e-6)
        assert info[8] == pytest.approx(-2 * math.pi) and info[9] == pytest.approx(2 * math.pi)
    assert list(EFFORT_LIMITS_NM) == [56, 56, 56, 12, 12, 12]
    np.testing.assert_allclose(np.degrees(SPEED_LIMITS_RAD_S), [180, 180, 180, 360, 360, 360])


def test_urdf_has_sensor_and_probe_and_no_package_urls():
    text = ur3_urdf_text()
    assert '<link name="ft_sensor">' in text and '<link name="probe">' in text
    assert "package://" not in text
    assert 'effort="330' not in text and 'effort="150' not in text
