"""Cages coupled with skeletons (Corda, Thiery, Livesu, Puppo, Boubekeur, Scateni, CGF 2020).

A skeleton (joints and bones) is embedded in a cage binding. The joints get cage coordinates
from the binding's own method, so a cage edit moves them (cage -> skeleton, `SkeletonRig.joints`).
A skeleton pose skins the model by linear blend skinning and finds the cage that best reproduces
that skinned model (skeleton -> cage, `SkeletonRig.pose`):

    C' = argmin_C  |P(C) - V'|^2 + mu |P_J(C) - J'|^2 + lam |C - C_0|^2,

with `P` the binding's posing (`W C` for the linear methods), `V'` the LBS-posed points, `J'` the
posed joints, `P_J` the joints' posing and `C_0` the cage vertices moved rigidly with their nearest
bone (the small regulariser that fixes the directions no point constrains). For the linear
methods this is one linear solve whose matrix is factored once at binding time; for the
normal-control methods (Green, QGC, Somigliana; the report's remark on more complex coupling) it
is a Gauss-Newton (Levenberg-Marquardt) solve through the method's own posing, started from the
linear solution, differentiable by the implicit function theorem.

Skinning weights: the binding's coordinates transferred to the bones: every cage vertex is
assigned to its nearest bone, and a point's weight for a bone is the sum of its (positive parts
of) coordinates of the cage vertices assigned to that bone, normalized. For a `bbw` binding these
are its own bounded biharmonic weights; any `(n, B)` weights can be passed instead.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from ._binding import Binding, bind
from ._errors import CagejaxError, OptionError
from ._lbs import lbs_deform
from ._registry import get_method


class SkeletonError(CagejaxError):
    """A skeleton that does not fit its binding: joints outside the cage, bad bones, bad poses."""


def _segment_distances(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`(n, B)` distances from points to the segments `a_k b_k`."""
    ab = b - a
    t = np.einsum("nbk,bk->nb", points[:, None, :] - a[None], ab) / np.maximum(
        np.sum(ab * ab, axis=1), 1e-300
    )
    t = np.clip(t, 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=2)


def rotation_matrix(axis_angle: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    """Rodrigues' formula `exp([w]x)` for axis-angle vectors `w`, smooth (and differentiable)
    at `w = 0`."""
    w = jnp.asarray(axis_angle)
    theta2 = jnp.sum(w * w, axis=-1)[..., None, None]
    small = theta2 < 1e-8
    safe = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(safe)
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / safe)
    zero = jnp.zeros_like(w[..., 0])
    k = jnp.stack([jnp.stack([zero, -w[..., 2], w[..., 1]], -1),
                   jnp.stack([w[..., 2], zero, -w[..., 0]], -1),
                   jnp.stack([-w[..., 1], w[..., 0], zero], -1)], -2)  # fmt: skip
    eye = jnp.broadcast_to(jnp.eye(3, dtype=w.dtype), k.shape)
    return eye + a * k + b * (k @ k)


def _residuals(cage_flat, rig, data):
    targets, joint_targets, prior = data
    cage = cage_flat.reshape(prior.shape)
    r_points = rig.binding.deform(cage) - targets
    r_joints = jnp.sqrt(rig.joint_weight) * (rig.joint_binding.deform(cage) - joint_targets)
    r_prior = jnp.sqrt(rig.reg) * (cage - prior)
    return jnp.concatenate([r_points.reshape(-1), r_joints.reshape(-1), r_prior.reshape(-1)])


class SkeletonRig(eqx.Module):
    """A skeleton coupled with a cage binding (Corda et al. 2020). Made by `bind_skeleton`.

    **Fields:** `binding` (the model's cage binding), `joint_binding` (the joints' cage
    coordinates), `rest_joints (J, 3)`, `bones (B, 2)` (parent, child joint), `parent_bone (B,)`
    (the bone whose child joint is this bone's parent joint, `-1` for roots; static),
    `skinning_weights (n, B)`, `vertex_bone (c,)` (nearest bone of each cage vertex), and the
    least-squares data: `offset (n, 3)` and `weights (n, c)` of the affine posing `b + W C`,
    the Cholesky factor of the normal matrix, `joint_weight` and `reg`.
    """

    binding: Binding
    joint_binding: Binding
    rest_joints: Float[Array, "J 3"]
    bones: Int[Array, "B 2"]
    skinning_weights: Float[Array, "n B"]
    vertex_bone: Int[Array, " c"]
    offset: Float[Array, "n 3"]
    joint_offset: Float[Array, "J 3"]
    cholesky: Float[Array, "c c"]
    joint_weight: Float[Array, ""]
    reg: Float[Array, ""]
    parent_bone: tuple[int, ...] = eqx.field(static=True)
    joint_owner: tuple[int, ...] = eqx.field(static=True)
    nonlinear: bool = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)

    @property
    def n_bones(self) -> int:
        return self.bones.shape[0]

    def joints(self, deformed_cage: Float[ArrayLike, "*batch c 3"]) -> Float[Array, "*batch J 3"]:
        """Joint positions implied by a deformed cage (cage -> skeleton)."""
        return self.joint_binding.deform(deformed_cage)

    def forward_kinematics(
        self, rotations: Float[ArrayLike, "B 3 3"], root_translation: Float[ArrayLike, " 3"] | None = None
    ) -> Float[Array, "B 4 4"]:
        """World transforms `(B, 4, 4)` of the bones from local rotations `(B, 3, 3)`, each about
        its bone's parent joint and applied after its parent bone's transform (roots are moved by
        `root_translation`)."""
        rotations = jnp.asarray(rotations)
        if rotations.shape != (self.n_bones, 3, 3):
            raise SkeletonError(f"rotations must have shape ({self.n_bones}, 3, 3), got {rotations.shape}")
        dtype = jnp.result_type(rotations.dtype, self.rest_joints.dtype)
        shift = jnp.zeros(3, dtype) if root_translation is None else jnp.asarray(root_translation, dtype)
        out: list[Array | None] = [None] * self.n_bones
        for b in _topological(self.parent_bone):
            pivot = self.rest_joints[self.bones[b, 0]].astype(dtype)
            local = jnp.eye(4, dtype=dtype)
            local = local.at[:3, :3].set(rotations[b].astype(dtype))
            local = local.at[:3, 3].set(pivot - rotations[b].astype(dtype) @ pivot)
            parent = self.parent_bone[b]
            if parent < 0:
                world = local.at[:3, 3].add(shift)
            else:
                world = out[parent] @ local
            out[b] = world
        return jnp.stack(out)

    def posed_joints(self, transforms: Float[ArrayLike, "B 4 4"]) -> Float[Array, "J 3"]:
        """Joints moved by the bones: each joint by the first bone that has it as an end (parent
        joints of roots by the root bone, the others by the bone ending there)."""
        transforms = jnp.asarray(transforms)
        t = transforms[np.asarray(self.joint_owner)]
        return jnp.einsum("jab,jb->ja", t[:, :3, :3], self.rest_joints.astype(t.dtype)) + t[:, :3, 3]

    def pose(
        self,
        transforms: Float[ArrayLike, "B 4 4"] | None = None,
        *,
        rotations: Float[ArrayLike, "B 3 3"] | None = None,
        root_translation: Float[ArrayLike, " 3"] | None = None,
    ) -> tuple[Float[Array, "c 3"], Float[Array, "n 3"]]:
        """Skeleton -> cage: the cage fitting an LBS pose of the model, and the model it poses.

        Give bone world `transforms (B, 4, 4)` (acting on rest positions), or local joint
        `rotations (B, 3, 3)` (with an optional `root_translation`) for `forward_kinematics`.

        **Returns:** `(cage_vertices (c, 3), points (n, 3))`, where `points = binding.deform(cage)`.
        """
        if (transforms is None) == (rotations is None):
            raise OptionError("give exactly one of transforms or rotations")
        if rotations is not None:
            rotations = jnp.asarray(rotations)
            if rotations.shape != (self.n_bones, 3, 3):
                raise SkeletonError(f"rotations must have shape ({self.n_bones}, 3, 3), got {rotations.shape}")
            shift = jnp.zeros(3, rotations.dtype) if root_translation is None else jnp.asarray(root_translation)
            return _pose_rotations(self, rotations, shift)
        transforms = jnp.asarray(transforms)
        if transforms.shape != (self.n_bones, 4, 4):
            raise SkeletonError(f"transforms must have shape ({self.n_bones}, 4, 4), got {transforms.shape}")
        return _pose_transforms(self, transforms)

    def _fit(self, transforms: Float[Array, "B 4 4"]) -> tuple[Float[Array, "c 3"], Float[Array, "n 3"]]:
        dtype = jnp.result_type(transforms.dtype, self.offset.dtype)
        t34 = transforms[:, :3, :].astype(dtype)
        points = self.binding.points.astype(dtype)
        targets = lbs_deform(points, self.skinning_weights.astype(dtype), t34)
        joint_targets = self.posed_joints(transforms).astype(dtype)
        rest_cage = self.binding.cage.vertices.astype(dtype)
        tv = t34[self.vertex_bone]
        prior = jnp.einsum("cab,cb->ca", tv[:, :, :3], rest_cage) + tv[:, :, 3]
        w = self.binding.weights.astype(dtype)
        wj = self.joint_binding.weights.astype(dtype)
        rhs = (w.T @ (targets - self.offset.astype(dtype))
               + self.joint_weight * (wj.T @ (joint_targets - self.joint_offset.astype(dtype)))
               + self.reg * prior)  # fmt: skip
        cage = jsl.cho_solve((self.cholesky.astype(dtype), True), rhs)
        if self.nonlinear:
            cage = _levenberg_marquardt(self, cage, (targets, joint_targets, prior))
        return cage, self.binding.deform(cage)


def _levenberg_marquardt(rig: SkeletonRig, start: Array, data) -> Array:
    """Minimise `|r(C)|^2` (the `_residuals`) by Levenberg-Marquardt from `start`, then one Newton
    step whose derivative is the implicit-function-theorem derivative of the minimiser
    (`dC/dtheta = -H^{-1} d(grad)/dtheta`), so gradients do not flow through the iterations."""
    shape = start.shape
    frozen = jax.lax.stop_gradient((rig, data))

    def cost(x):
        r = _residuals(x, *frozen)
        return jnp.sum(r * r)

    def body(state):
        x, mu, k, _, c = state
        r = _residuals(x, *frozen)
        jac = jax.jacfwd(_residuals)(x, *frozen)
        jtj = jac.T @ jac
        g = jac.T @ r
        damp = mu * jnp.mean(jnp.diag(jtj))
        step = jnp.linalg.solve(jtj + damp * jnp.eye(x.shape[0], dtype=x.dtype), -g)
        trial = x + step
        c_trial = cost(trial)
        better = c_trial < c
        x = jnp.where(better, trial, x)
        small = jnp.linalg.norm(step) <= 1e-12 * (1.0 + jnp.linalg.norm(x))
        return x, jnp.where(better, mu * 0.3, mu * 4.0), k + 1, small, jnp.where(better, c_trial, c)

    def cond(state):
        _, _, k, done, _ = state
        return (k < rig.max_steps) & ~done

    x0 = jax.lax.stop_gradient(start.reshape(-1))
    state = (x0, jnp.asarray(1e-3, x0.dtype), jnp.asarray(0), jnp.asarray(False), cost(x0))
    x_star = jax.lax.stop_gradient(jax.lax.while_loop(cond, body, state)[0])

    def grad_x(x, rig, data):
        return jax.grad(lambda y: 0.5 * jnp.sum(_residuals(y, rig, data) ** 2))(x)

    hess = jax.lax.stop_gradient(jax.jacfwd(grad_x)(x_star, *frozen))
    newton = x_star - jnp.linalg.solve(hess, grad_x(x_star, rig, data))
    return newton.reshape(shape)


@eqx.filter_jit
def _pose_transforms(rig: SkeletonRig, transforms):
    return rig._fit(transforms)


@eqx.filter_jit
def _pose_rotations(rig: SkeletonRig, rotations, shift):
    return rig._fit(rig.forward_kinematics(rotations, shift))


def _topological(parent_bone: tuple[int, ...]) -> list[int]:
    order, done = [], set()

    def visit(b):
        if b in done:
            return
        if parent_bone[b] >= 0:
            visit(parent_bone[b])
        done.add(b)
        order.append(b)

    for b in range(len(parent_bone)):
        visit(b)
    return order


def _joint_owner(bones: np.ndarray, n_joints: int) -> tuple[int, ...]:
    """The bone that moves each joint: the bone ending at it, else the first bone starting there."""
    owner = np.full(n_joints, -1, np.int64)
    for b in reversed(range(len(bones))):
        owner[bones[b, 0]] = b
    for b in reversed(range(len(bones))):
        owner[bones[b, 1]] = b
    if np.any(owner < 0):
        raise SkeletonError(f"joints {np.flatnonzero(owner < 0).tolist()} belong to no bone")
    return tuple(int(o) for o in owner)


def _bone_hierarchy(bones: np.ndarray, n_joints: int) -> tuple[int, ...]:
    ending = {}
    for b, (_, c) in enumerate(bones.tolist()):
        if c in ending:
            raise SkeletonError(
                f"joint {c} is the child joint of bones {ending[c]} and {b} (a skeleton is a forest)"
            )
        ending[c] = b
    parent = tuple(ending.get(p, -1) for p, _ in bones.tolist())
    for b in range(len(parent)):  # cycles
        seen, cur = set(), b
        while cur >= 0:
            if cur in seen:
                raise SkeletonError(f"bones form a cycle through bone {b}")
            seen.add(cur)
            cur = parent[cur]
    return parent


def bind_skeleton(
    binding: Binding,
    joints: Float[ArrayLike, "J 3"],
    bones: Sequence[tuple[int, int]] | Int[ArrayLike, "B 2"],
    *,
    skinning_weights: Float[ArrayLike, "n B"] | None = None,
    joint_weight: float = 1.0,
    reg: float = 1e-3,
    max_steps: int = 50,
) -> SkeletonRig:
    """Couple a skeleton with a cage binding (Corda et al. 2020).

    **Arguments:**

    - `binding`: the model's cage binding (`cagejax.bind`).
    - `joints`: `(J, 3)` rest joint positions, inside the cage.
    - `bones`: `(parent_joint, child_joint)` pairs; a joint ends at most one bone (a forest).
    - `skinning_weights`: `(n, B)` LBS weights of the model points; default the binding's
      coordinates transferred to the bones (see the module docstring).
    - `joint_weight`: weight of the joints in the cage fit relative to all the model points
      together (`mu = joint_weight * n / J`), so that the fitted cage carries the posed joints.
    - `reg`: the regulariser's weight relative to the mean diagonal of `W^T W`.
    - `max_steps`: at most this many Levenberg-Marquardt steps for the normal-control methods
      (the best iterate so far is used if the steps run out).

    **Returns:** a `SkeletonRig` with `pose(...)` (skeleton -> cage) and `joints(cage)`.
    """
    if not isinstance(binding, Binding):
        raise SkeletonError(f"expected a Binding, got {type(binding).__name__}")
    j = np.asarray(joints, dtype=float)
    if j.ndim != 2 or j.shape[1] != 3 or len(j) < 2:
        raise SkeletonError(f"joints must have shape (J, 3) with J >= 2, got {j.shape}")
    if not np.all(np.isfinite(j)):
        raise SkeletonError("joints contain NaN or Inf")
    b = np.asarray(bones, dtype=np.int64).reshape(-1, 2)
    if len(b) == 0 or b.min() < 0 or b.max() >= len(j):
        raise SkeletonError(f"bones must index the {len(j)} joints, got {b.tolist()}")
    if np.any(b[:, 0] == b[:, 1]):
        raise SkeletonError(f"bone {int(np.flatnonzero(b[:, 0] == b[:, 1])[0])} joins a joint to itself")
    parent = _bone_hierarchy(b, len(j))
    import igl

    cage = binding.cage
    wind = igl.winding_number(np.asarray(cage.vertices, float), np.asarray(cage.all_triangles, np.int64), j)
    outside = np.flatnonzero(np.asarray(wind) < 0.5)
    if outside.size:
        raise SkeletonError(f"joints {outside.tolist()} lie outside the cage")
    method = get_method(binding.method)
    options = {}
    if binding.method == "bbw" and "tet_vertices" in binding.extra:
        options["embedding"] = (np.asarray(binding.extra["tet_vertices"]), np.asarray(binding.extra["tets"]))
    elif binding.method in ("green",):
        options = {k: v for k, v in binding.options if k in ("exterior", "eps")}
    joint_binding = bind(j, cage, binding.method, **options)

    c = cage.n_vertices
    cv = np.asarray(cage.vertices, float)
    vertex_bone = np.argmin(_segment_distances(cv, j[b[:, 0]], j[b[:, 1]]), axis=1)
    n = binding.n_points
    if skinning_weights is None:
        w = np.maximum(np.asarray(binding.weights, float)[:, :c], 0.0)
        assign = np.zeros((c, len(b)))
        assign[np.arange(c), vertex_bone] = 1.0
        sw = w @ assign
        sw = sw / np.maximum(sw.sum(axis=1, keepdims=True), 1e-300)
    else:
        sw = np.asarray(skinning_weights, float)
        if sw.shape != (n, len(b)):
            raise SkeletonError(f"skinning_weights must have shape ({n}, {len(b)}), got {sw.shape}")
        if not np.allclose(sw.sum(axis=1), 1.0, atol=1e-6):
            raise SkeletonError("skinning_weights rows must sum to one")

    # the posing as b + W C (exact for the linear methods; the linearisation's start otherwise)
    dtype = binding.weights.dtype
    zeros = jnp.zeros((c, 3), dtype)
    offset = binding.deform(zeros) if not method.properties.normal_control else jnp.zeros((n, 3), dtype)
    joint_offset = (
        joint_binding.deform(zeros) if not method.properties.normal_control else jnp.zeros((len(j), 3), dtype)
    )
    W = np.asarray(binding.weights, float)[:, :c]
    Wj = np.asarray(joint_binding.weights, float)[:, :c]
    mu = joint_weight * n / len(j)
    normal = W.T @ W
    lam = reg * float(np.trace(normal)) / c
    normal = normal + mu * (Wj.T @ Wj) + lam * np.eye(c)
    chol = np.linalg.cholesky(normal)
    return SkeletonRig(
        binding=binding,
        joint_binding=joint_binding,
        rest_joints=jnp.asarray(j),
        bones=jnp.asarray(b, dtype=jnp.int32),
        skinning_weights=jnp.asarray(sw),
        vertex_bone=jnp.asarray(vertex_bone, dtype=jnp.int32),
        offset=jnp.asarray(offset),
        joint_offset=jnp.asarray(joint_offset),
        cholesky=jnp.asarray(chol),
        joint_weight=jnp.asarray(mu),
        reg=jnp.asarray(lam),
        parent_bone=parent,
        joint_owner=_joint_owner(b, len(j)),
        nonlinear=bool(method.properties.normal_control),
        max_steps=int(max_steps),
    )


__all__ = ["SkeletonError", "SkeletonRig", "bind_skeleton", "rotation_matrix"]
