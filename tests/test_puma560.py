"""The PUMA 560 URDF in data/ is the DH table of Armstrong, Khatib and Burdick (1986), converted correctly."""

import numpy as np
import pinocchio as pin

from .conftest import PUMA_URDF

QN = np.array([0, np.pi / 4, np.pi, 0, np.pi / 4, 0])
# Gravity torque at qn from the reference table (N m).
G_QN = np.array([0, 31.6399, 6.0351, 0, 0.0283, 0])


def test_gravity_at_nominal_matches_reference():
    model = pin.buildModelFromUrdf(str(PUMA_URDF))
    g = pin.computeGeneralizedGravity(model, model.createData(), QN)
    np.testing.assert_allclose(g, G_QN, atol=6e-5)


def test_model_shape_and_names():
    model = pin.buildModelFromUrdf(str(PUMA_URDF))
    assert model.name == "puma560"
    assert model.nq == model.nv == 6
    assert [model.names[i] for i in range(1, 7)] == [f"joint_{i}" for i in range(1, 7)]
    np.testing.assert_allclose(np.degrees(model.upperPositionLimit), [160, 225, 45, 170, 100, 266])
    np.testing.assert_allclose(model.gravity.linear, [0, 0, -9.81])


def test_total_mass_is_the_table_sum():
    model = pin.buildModelFromUrdf(str(PUMA_URDF))
    assert abs(sum(i.mass for i in model.inertias) - (17.4 + 4.8 + 0.82 + 0.34 + 0.09)) < 1e-12


def test_dh_frames_reproduce_forward_kinematics():
    """The flange position equals the product of standard DH transforms at random angles."""
    a = [0, 0.4318, 0.0203, 0, 0, 0]
    alpha = [np.pi / 2, 0, -np.pi / 2, np.pi / 2, -np.pi / 2, 0]
    d = [0, 0, 0.15005, 0.4318, 0, 0]
    model = pin.buildModelFromUrdf(str(PUMA_URDF))
    data = model.createData()
    fid = model.getFrameId("tool0")
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform(-np.pi, np.pi, 6)
        t = np.eye(4)
        for i in range(6):
            ct, st, ca, sa = np.cos(q[i]), np.sin(q[i]), np.cos(alpha[i]), np.sin(alpha[i])
            t = t @ np.array(
                [
                    [ct, -st * ca, st * sa, a[i] * ct],
                    [st, ct * ca, -ct * sa, a[i] * st],
                    [0, sa, ca, d[i]],
                    [0, 0, 0, 1],
                ]
            )
        pin.framesForwardKinematics(model, data, q)
        np.testing.assert_allclose(data.oMf[fid].homogeneous, t, atol=1e-12)
