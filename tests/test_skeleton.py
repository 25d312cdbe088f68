"""Cages coupled with skeletons (Corda et al. 2020): rest pose, rigid motions, joints round trip,
gradients with respect to bone rotations, the Gauss-Newton coupling for Green coordinates."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import cagejax as cj
from cagejax import shapes
from cagejax import skeleton as sk


@pytest.fixture(scope="module")
def bar():
    """A 4 x 1 x 1 bar cage subdivided along x, points inside, and a 3-bone chain along its axis."""
    cage = shapes.box((0.0, 0.0, 0.0), (4.0, 1.0, 1.0), divisions=(4, 1, 1))
    axes = (np.linspace(0.1, 3.9, 12), np.linspace(0.15, 0.85, 3), np.linspace(0.15, 0.85, 3))
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    joints = np.array([[0.3, 0.5, 0.5], [1.5, 0.5, 0.5], [2.5, 0.5, 0.5], [3.7, 0.5, 0.5]])
    return cage, g, joints, [(0, 1), (1, 2), (2, 3)]


@pytest.fixture(scope="module")
def rig_mvc(bar):
    cage, points, joints, bones = bar
    return sk.bind_skeleton(cj.bind(points, cage, "mvc"), joints, bones)


def _rigid(rng):
    r = np.asarray(sk.rotation_matrix(jnp.asarray(rng.normal(size=3))))
    t = rng.normal(size=3)
    return r, t


def _same_transform(r, t, n_bones):
    out = np.tile(np.eye(4), (n_bones, 1, 1))
    out[:, :3, :3], out[:, :3, 3] = r, t
    return out


def test_rest_pose_gives_rest_cage(bar, rig_mvc):
    cage, points, joints, _ = bar
    c, p = rig_mvc.pose(np.tile(np.eye(4), (3, 1, 1)))
    np.testing.assert_allclose(c, cage.vertices, atol=1e-12 * cage.diagonal())
    np.testing.assert_allclose(p, points, atol=1e-12 * cage.diagonal())
    np.testing.assert_allclose(rig_mvc.joints(cage.vertices), joints, atol=1e-12)
    c2, _ = rig_mvc.pose(rotations=np.tile(np.eye(3), (3, 1, 1)))
    np.testing.assert_allclose(c2, cage.vertices, atol=1e-12 * cage.diagonal())
    np.testing.assert_allclose(rig_mvc.skinning_weights.sum(axis=1), 1.0, atol=1e-12)


def test_rigid_motion_gives_rigid_cage(bar, rig_mvc):
    cage, points, joints, _ = bar
    r, t = _rigid(np.random.default_rng(0))
    v = np.asarray(cage.vertices)
    c, p = rig_mvc.pose(_same_transform(r, t, 3))
    np.testing.assert_allclose(c, v @ r.T + t, atol=1e-10 * cage.diagonal())
    np.testing.assert_allclose(p, points @ r.T + t, atol=1e-10 * cage.diagonal())
    np.testing.assert_allclose(rig_mvc.joints(c), joints @ r.T + t, atol=1e-10 * cage.diagonal())
    # the same rigid motion through forward kinematics: root rotation, children unrotated
    rotations = np.stack([r, np.eye(3), np.eye(3)])
    shift = t + r @ joints[0] - joints[0]
    c2, _ = rig_mvc.pose(rotations=rotations, root_translation=shift)
    np.testing.assert_allclose(c2, v @ r.T + t, atol=1e-10 * cage.diagonal())


def test_joints_round_trip(bar, rig_mvc):
    """skeleton -> cage -> skeleton: the fitted cage carries the posed joints; a larger joint
    weight carries them closer."""
    cage, points, joints, bones = bar
    rotations = sk.rotation_matrix(jnp.array([[0.0, 0.0, 0.1], [0.0, 0.0, 0.35], [0.0, 0.3, 0.0]]))
    transforms = rig_mvc.forward_kinematics(rotations)
    target = rig_mvc.posed_joints(transforms)
    c, _ = rig_mvc.pose(transforms)
    err = float(jnp.abs(rig_mvc.joints(c) - target).max())
    assert err < 0.02 * cage.diagonal()
    stiff = sk.bind_skeleton(rig_mvc.binding, joints, bones, joint_weight=100.0)
    c_stiff, _ = stiff.pose(transforms)
    assert float(jnp.abs(stiff.joints(c_stiff) - target).max()) < 0.3 * err
    # cage -> skeleton -> cage: the joints of an edited cage, posed back, give that cage again
    # when the edit is a pose of the skeleton itself (here: the rest pose moved rigidly)
    r, t = _rigid(np.random.default_rng(1))
    edited = np.asarray(cage.vertices) @ r.T + t
    moved = rig_mvc.joints(edited)
    np.testing.assert_allclose(moved, joints @ r.T + t, atol=1e-10 * cage.diagonal())
    c_back, _ = rig_mvc.pose(_same_transform(r, t, 3))
    np.testing.assert_allclose(c_back, edited, atol=1e-10 * cage.diagonal())


@pytest.mark.slow
def test_pose_gradient_matches_finite_differences(bar, rig_mvc):
    cage, points, _, _ = bar
    target = points + 0.1 * np.sin(points)

    def loss(axis_angles):
        _, p = rig_mvc.pose(rotations=sk.rotation_matrix(axis_angles))
        return jnp.sum((p - target) ** 2)

    check_grads(
        jax.jit(loss),
        (jnp.array([[0.1, -0.2, 0.3], [0.0, 0.2, -0.1], [0.3, 0.0, 0.0]]),),
        order=1,
        modes=("rev",),
        atol=1e-6,
        rtol=1e-6,
    )
    g = jax.grad(loss)(jnp.zeros((3, 3)))  # at the rest pose (Rodrigues at angle 0)
    assert bool(jnp.all(jnp.isfinite(g)))


def test_pose_gradient_wrt_transforms(bar, rig_mvc):
    """The linear fit is a fixed linear map of the LBS targets: its gradient, checked in one
    direction against central differences."""
    cage, points, _, _ = bar
    transforms = np.tile(np.eye(4), (3, 1, 1))
    transforms[1, :3, :3] = np.asarray(sk.rotation_matrix(jnp.array([0.0, 0.0, 0.3])))
    direction = np.zeros_like(transforms)
    direction[:, :3, :] = np.random.default_rng(3).normal(size=(3, 3, 4))

    def loss(t):
        c, p = rig_mvc.pose(t)
        return jnp.sum(jnp.sin(p)) + jnp.sum(c**2)

    g = jax.grad(loss)(jnp.asarray(transforms))
    h = 1e-6
    fd = (loss(transforms + h * direction) - loss(transforms - h * direction)) / (2 * h)
    np.testing.assert_allclose(jnp.sum(g * direction), fd, rtol=1e-6)


def test_pose_jit_and_float32(bar, rig_mvc):
    cage, points, _, _ = bar
    rot = sk.rotation_matrix(jnp.array([[0.0, 0.1, 0.0], [0.0, 0.0, 0.2], [0.1, 0.0, 0.0]]))
    c, p = jax.jit(lambda r, rot: r.pose(rotations=rot))(rig_mvc, rot)
    c0, p0 = rig_mvc.pose(rotations=rot)
    np.testing.assert_allclose(c, c0, atol=1e-12)
    c32, p32 = rig_mvc.pose(rotations=rot.astype(jnp.float32))
    assert bool(jnp.all(jnp.isfinite(p32)))
    np.testing.assert_allclose(p32, p0, atol=1e-4 * cage.diagonal())


@pytest.mark.slow
def test_green_coupling_gauss_newton(bar):
    cage, points, joints, bones = bar
    rig = sk.bind_skeleton(cj.bind(points, cage.triangulated(), "green"), joints, bones)
    assert rig.nonlinear
    v = np.asarray(cage.vertices)
    c, p = rig.pose(np.tile(np.eye(4), (3, 1, 1)))
    np.testing.assert_allclose(c, v, atol=1e-8 * cage.diagonal())
    r, t = _rigid(np.random.default_rng(2))
    c, p = rig.pose(_same_transform(r, t, 3))
    np.testing.assert_allclose(c, v @ r.T + t, atol=1e-7 * cage.diagonal())
    np.testing.assert_allclose(p, points @ r.T + t, atol=1e-7 * cage.diagonal())
    # a bent pose: the Gauss-Newton fit through Green posing beats the linear start
    rot = sk.rotation_matrix(jnp.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.4], [0.0, 0.0, 0.4]]))
    transforms = rig.forward_kinematics(rot)
    c, p = rig.pose(transforms)
    lbs = cj.lbs_deform(points, rig.skinning_weights, transforms[:, :3, :])
    linear = sk.bind_skeleton(cj.bind(points, cage.triangulated(), "mvc"), joints, bones)
    _, p_lin = linear.pose(transforms)
    assert float(jnp.sum((p - lbs) ** 2)) < float(jnp.sum((p_lin - lbs) ** 2))
    # gradients through the solve (implicit function theorem) match finite differences

    def loss(axis_angles):
        _, q = rig.pose(rotations=sk.rotation_matrix(axis_angles))
        return jnp.sum((q - lbs) ** 2)

    check_grads(jax.jit(loss), (jnp.array([[0.0, 0.1, 0.0], [0.0, 0.0, 0.3], [0.1, 0.0, 0.2]]),), order=1,
                modes=("rev",), atol=1e-6, rtol=1e-6)  # fmt: skip


def test_errors(bar, rig_mvc):
    cage, points, joints, bones = bar
    binding = rig_mvc.binding
    with pytest.raises(sk.SkeletonError, match=r"joints \[1\] lie outside the cage"):
        sk.bind_skeleton(binding, np.array([joints[0], [9.0, 0.5, 0.5]]), [(0, 1)])
    with pytest.raises(sk.SkeletonError, match="cycle"):
        sk.bind_skeleton(binding, joints[:3], [(0, 1), (1, 2), (2, 0)])
    with pytest.raises(sk.SkeletonError, match="child joint of bones"):
        sk.bind_skeleton(binding, joints[:3], [(0, 2), (1, 2)])
    with pytest.raises(sk.SkeletonError, match="must index"):
        sk.bind_skeleton(binding, joints, [(0, 7)])
    with pytest.raises(sk.SkeletonError, match=r"transforms must have shape \(3, 4, 4\)"):
        rig_mvc.pose(np.eye(4)[None])
    with pytest.raises(cj.OptionError, match="exactly one"):
        rig_mvc.pose()
    assert issubclass(sk.SkeletonError, cj.CagejaxError)
