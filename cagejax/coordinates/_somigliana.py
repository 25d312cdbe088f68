"""Somigliana coordinates (Chen, de Goes, Desbrun 2023) in closed form.

The matrix-valued coordinates are boundary integrals of the Kelvin kernels (docs/formulas.md §7.1),
``K_t = int_t K dxi`` and ``T_i = sum_{t ni i} int_t Gamma_i T dxi``. They are evaluated in
closed form through harmonic and biharmonic single-layer potentials of each face (Thiery,
Michel, Chen 2024, Eq. 49; docs/formulas.md §7.3), with ``mu = 1`` (``T`` does not depend on ``mu``;
``K`` and the traction scale as ``1/mu`` and ``mu``):

    K_t     = psi_t I - H(psibar_t) / (2 (1 - nu))
    T_t^k   = phi_t^k I + (1 - 2 nu) / (2 (1 - nu)) (n grad(psi_t^k)^T - grad(psi_t^k) n^T)
              + h_t H(psi_t^k) / (2 (1 - nu))

with ``psi_t = int_t 1/(4 pi r)`` and ``phi_t^k`` the Green coordinate terms (§5.1),
``psibar_t = int_t r / (8 pi)``, ``psi_t^k = int_t Gamma_k / (4 pi r)`` and ``h_t = n . (t_0 - x)``.
Their gradients and Hessians are closed forms too (divergence theorem in the face plane, then
differentiated analytically; see `_face_derivatives`): every face term is O(1) elementwise work
in the structure-of-arrays layout, like MVC or Green coordinates, with no autodiff in the kernel.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from .._numerics import (
    adjugate3,
    bbox_diagonal,
    default_rel_eps,
    floating_dtype,
    safe_div,
    safe_sqrt,
    vcross,
    vdot,
    vsub,
)
from .._registry import Method, MethodProperties, choice, pointwise_options, real, register
from ._green import (
    cage_contact,
    contact_hats,
    edge_q,
    green_face_terms,
    lipman_stretch,
    snap_offsets,
    unit_normals,
)
from ._kernels import map_points_whole_batches
from ._kernels import triangle_set as face_set
from ._rotations import cayley, similarity_registration

_FOUR_PI = 4.0 * np.pi


def check_nu(nu) -> float:
    nu = float(nu)
    if not (0.0 <= nu < 0.5) or not np.isfinite(nu):
        raise ValueError(f"Poisson ratio nu must be in [0, 0.5), got {nu}")
    return nu


def _check_variant(variant) -> None:
    if variant not in ("global", "local"):
        raise ValueError(f"variant must be 'global' or 'local', got {variant!r}")


def _inv(x):
    """``1 / x`` with 0 (value and derivative) where ``x == 0``."""
    return safe_div(jnp.ones_like(x), x)


def _scale(c, v):
    return tuple(c * x for x in v)


def _vadd(*vs):
    return tuple(sum(v[j] for v in vs) for j in range(3))


def _face_derivatives(y, faces, g, contact=None):
    """Closed-form first and second derivatives of ``psibar_t`` and ``psi_t^k`` at ``y``.

    Returns SoA values ``(grads, factors, (phi_t, psi, h))`` (raw solid angle, no on-cage
    snapping): ``grads[0] = grad psibar`` and ``grads[1 + k] = grad psi^k`` (3-tuples of ``(t,)``
    arrays); ``factors`` the first derivatives the Hessians are made of (`_hessian_entries`):
    ``grad psi``, ``grad int_e r`` per edge, ``grad phi^k`` and ``{e: grad int_e Gamma_k / r}``.

    Gradients (divergence theorem in the face plane, ``m_e`` the outward in-plane edge normals,
    ``u_e`` the edge directions, ``a_e`` the offset from ``y`` to the edge start and
    ``a_e^perp`` its part normal to the edge, ``s`` the coordinate along the edge):

        grad psibar = -(4 pi h psi n + sum_e m_e int_e r) / (8 pi)
        grad psi^k  = phi^k n + psi g_k - sum_e m_e int_e Gamma_k / r / (4 pi)

    with ``int_e r = (s r |_e + |a^perp|^2 Lambda_e) / 2``, ``int_e 1/r = Lambda_e`` and
    ``int_e s/r = r |_e``. Their derivatives are again closed forms:

        grad int_e r   = -(a^perp Lambda_e + u_e r |_e)
        grad Lambda_e  = l_e (a / |a| + b / |b|) / q_e,   q_e = |a| |b| + a . b
        grad psi       = sigma n - sum_e m_e Lambda_e / (4 pi)
        grad sigma     = -sum_e J_e (|a| + |b|) / (4 pi |a| |b| q_e)   (solid angle, Biot-Savart)
        grad phi^k     = (-(n . J_k) grad sigma + sum_e ((n x d_e) . J_k) grad C_e + P x d_k) / (2 A)

    (``a, b`` the offsets to the two ends of edge ``e``, ``J_e = b x a``, ``P``, ``C_e`` the
    Green-coordinate terms of §5.1, ``grad C_e = grad Lambda_e / (4 pi l_e)``). Every reciprocal
    is guarded (0 where it is singular, as the log term is on its edge segment), so points on
    faces, on the lines of the edges and on vertices give finite values and gradients;
    ``contact`` (`cage_contact`) makes the on-face, on-edge and on-vertex terms exact there.
    """
    e = tuple(vsub(p, y) for p in faces.corners)
    sigma, phi_t, psi, h, logs, d, _ = green_face_terms(e, faces, contact=contact)
    if contact is not None:
        e = snap_offsets(e, contact)
    on_edge = (None,) * 3 if contact is None else contact.edge
    lam = [lg[0] for lg in logs]
    jj = [lg[2] for lg in logs]  # |J_e|^2 = l_e^2 |a^perp|^2
    inv_d = [_inv(dv) for dv in d]
    inv_q = [_inv(edge_q(e[(v + 1) % 3], e[(v + 2) % 3], d[(v + 1) % 3], d[(v + 2) % 3], on_edge[v]))
             for v in range(3)]  # fmt: skip
    n = faces.normal
    w = (0.0, 0.0, 0.0)  # sum_e m_e int_e r
    grad_e_int = []  # grad int_e r, per edge
    grad_sigma = (0.0, 0.0, 0.0)
    grad_c = []  # grad C_e = grad Lambda_e / (4 pi l_e)
    edge_k = [(0.0, 0.0, 0.0) for _ in range(3)]  # sum_e m_e int_e Gamma_k / r
    grad_edge_k = [{} for _ in range(3)]  # {e: grad int_e Gamma_k / r}, the two edges at corner k
    m_lam = (0.0, 0.0, 0.0)  # sum_e m_e Lambda_e
    for v in range(3):
        ll = faces.edge_len[v]
        ia, ib = (v + 1) % 3, (v + 2) % 3
        a, b = e[ia], e[ib]
        u = tuple(-c / ll for c in faces.edge[v])  # from t_{v+1} to t_{v+2}
        m = tuple(c / ll for c in faces.n_cross_edge[v])  # outward in-plane edge normal
        s0, s1 = vdot(u, a), vdot(u, b)
        r0, r1 = d[ia], d[ib]
        dr = r1 - r0
        a_perp = tuple(a[j] - s0 * u[j] for j in range(3))
        edge_int = 0.5 * (s1 * r1 - s0 * r0 + (jj[v] / (ll * ll)) * lam[v])
        w = _vadd(w, _scale(edge_int, m))
        grad_e_int.append(tuple(-(a_perp[j] * lam[v] + u[j] * dr) for j in range(3)))
        unit_sum = tuple(a[j] * inv_d[ia] + b[j] * inv_d[ib] for j in range(3))  # a/|a| + b/|b|
        grad_lam = _scale(ll * inv_q[v], unit_sum)
        grad_dr = tuple(a[j] * inv_d[ia] - b[j] * inv_d[ib] for j in range(3))
        grad_c.append(_scale(inv_q[v] / _FOUR_PI, unit_sum))
        bs = (r0 + r1) * inv_d[ia] * inv_d[ib] * inv_q[v] / _FOUR_PI
        grad_sigma = _vadd(grad_sigma, _scale(-bs, logs[v][1]))
        m_lam = _vadd(m_lam, _scale(lam[v], m))
        ints = {ia: (s1 * lam[v] - dr) / ll, ib: (dr - s0 * lam[v]) / ll}
        grad_ints = {
            ia: tuple((-u[j] * lam[v] + s1 * grad_lam[j] - grad_dr[j]) / ll for j in range(3)),
            ib: tuple((u[j] * lam[v] - s0 * grad_lam[j] + grad_dr[j]) / ll for j in range(3)),
        }
        for k in (ia, ib):
            edge_k[k] = _vadd(edge_k[k], _scale(ints[k], m))
            grad_edge_k[k][v] = grad_ints[k]

    grad_psi = tuple(sigma * n[j] - m_lam[j] / _FOUR_PI for j in range(3))
    coef = [lam[v] / (_FOUR_PI * faces.edge_len[v]) for v in range(3)]
    p = tuple(-sigma * n[j] + sum(coef[v] * faces.n_cross_edge[v][j] for v in range(3)) for j in range(3))
    grads = [tuple(-(_FOUR_PI * h * psi * n[j] + w[j]) / (2.0 * _FOUR_PI) for j in range(3))]
    grad_phi = []
    for k in range(3):
        grads.append(tuple(phi_t[k] * n[j] + psi * g[k][j] - edge_k[k][j] / _FOUR_PI for j in range(3)))
        jk = logs[k][1]
        pxd = vcross(p, faces.edge[k])
        nj = vdot(n, jk)
        cj = [vdot(faces.n_cross_edge[v], jk) for v in range(3)]
        grad_phi.append(tuple(
            (-nj * grad_sigma[j] + sum(cj[v] * grad_c[v][j] for v in range(3)) + pxd[j]) / faces.area2
            for j in range(3)
        ))  # fmt: skip
    factors = (grad_psi, grad_e_int, grad_phi, grad_edge_k)
    return grads, factors, (phi_t, psi, h)


def _hessian_entries(factors, psi, h, faces, g):
    """The Hessians from the first-derivative factors of `_face_derivatives`, as nested tuples
    ``H[0..3][j][l] = d_l grad_j`` (``psibar``, then ``psi^k``):

        H(psibar) = -(4 pi (-psi n n^T + h n grad(psi)^T) + sum_e m_e grad(int_e r)^T) / (8 pi)
        H(psi^k)  = n grad(phi^k)^T + g_k grad(psi)^T - sum_e m_e grad(int_e Gamma_k / r)^T / (4 pi)
    """
    grad_psi, grad_e_int, grad_phi, grad_edge_k = factors
    n = faces.normal
    ms = [tuple(c / faces.edge_len[v] for c in faces.n_cross_edge[v]) for v in range(3)]
    c8 = -1.0 / (2.0 * _FOUR_PI)
    hess = [tuple(tuple(
        c8 * (-_FOUR_PI * psi * n[i] * n[j] + _FOUR_PI * h * n[i] * grad_psi[j]
              + sum(ms[v][i] * grad_e_int[v][j] for v in range(3)))
        for j in range(3)) for i in range(3))]  # fmt: skip
    for k in range(3):
        hess.append(tuple(tuple(
            n[i] * grad_phi[k][j] + g[k][i] * grad_psi[j]
            - sum(ms[v][i] * gr[j] for v, gr in grad_edge_k[k].items()) / _FOUR_PI
            for j in range(3)) for i in range(3)))  # fmt: skip
    return hess


def _sc_point(x, faces, g, incidence, diag, rel_eps, nu, layout="blocks"):
    """``(phi, T, K)`` at one point. On the cage (within ``rel_eps * diag``) the limit from inside:
    the singular terms take their exact on-face / on-edge / on-vertex values (`cage_contact`),
    which leaves the double-layer part of ``T`` off by its jump ``(I - C(x)) Gamma_i(x)`` with a
    free term ``C(x)`` that is a full matrix at edges and corners (docs/formulas.md §7.1). The
    interior limit has ``sum_i T_i = I``, so the jump is ``(I - sum_j T_j) Gamma_i(x)``.

    `layout="blocks"`: ``T`` as vertex blocks ``(c, 3, 3)`` and ``K`` as face blocks
    ``(t, 3, 3)``. `layout="rows"` (what a binding stores, `_deform_rows`): ``T`` by rows,
    ``(3, c, 3)`` with ``[a, i, b] = T_i[a, b]``, and ``K`` as ``K_t n_t`` by component,
    ``(3, t)`` (all posing needs), with their sum over faces ``(3,)``."""
    e = tuple(vsub(p, x) for p in faces.corners)
    contact = cage_contact(e, faces, diag, rel_eps)
    grads, factors, (phi_t, psi, h) = _face_derivatives(x, faces, g, contact)
    hess = _hessian_entries(factors, psi, h, faces, g)
    n = faces.normal
    c1 = (1.0 - 2.0 * nu) / (2.0 * (1.0 - nu))
    c2 = 1.0 / (2.0 * (1.0 - nu))
    # 3x3 blocks as 9 SoA components (row-major), faces on the minor axis
    if layout == "blocks":
        k_comp = [(psi if i == j else 0.0) - c2 * hess[0][i][j] for i in range(3) for j in range(3)]
        k_out = jnp.stack(k_comp, axis=-1).reshape(-1, 3, 3)
    else:  # K n = psi n - H(psibar) n / (2 (1 - nu))
        k_n = jnp.stack([psi * n[i] - c2 * vdot(hess[0][i], n) for i in range(3)])  # (3, t)
        k_out = (k_n, jnp.sum(k_n, axis=1))
    t_comp = []
    for k in range(3):
        gk = grads[k + 1]
        t_comp.append([
            (phi_t[k] if i == j else 0.0) + c1 * (n[i] * gk[j] - gk[i] * n[j]) + c2 * h * hess[k + 1][i][j]
            for i in range(3) for j in range(3)
        ])  # fmt: skip
    blocks = jnp.stack([jnp.concatenate([t_comp[k][c] for k in range(3)]) for c in range(9)])  # (9, 3t)
    t_flat = blocks @ incidence  # (9, c)
    jump = jnp.eye(3, dtype=t_flat.dtype).reshape(9) - jnp.sum(t_flat, axis=1)
    hats = contact_hats(contact, incidence)
    t_flat = t_flat + jnp.where(contact.any, jump[:, None] * hats[None, :], 0.0)
    if layout == "blocks":
        t_out = t_flat.T.reshape(-1, 3, 3)
    else:
        t_out = t_flat.reshape(3, 3, -1).swapaxes(1, 2)
    phi = (t_flat[0] + t_flat[4] + t_flat[8]) / 3.0  # tr(T_i) / 3: the Green coordinates
    return phi, t_out, k_out


def somigliana(
    points: Float[ArrayLike, "n 3"],
    cage_vertices: Float[ArrayLike, "c 3"],
    triangles: Int[ArrayLike, "t 3"],
    *,
    nu: float = 0.3,
    eps: float | None = None,
    batch_size: int | None = None,
) -> tuple[Float[Array, "n c 3 3"], Float[Array, "n t 3 3"]]:
    """Somigliana coordinates of ``points`` for a closed triangle cage (Chen et al. 2023).

    Closed form of Thiery, Michel, Chen 2024, Eq. 49 (docs/formulas.md §7.3), with ``mu = 1``.
    Inside the cage ``sum_i T_i = I`` and ``sum_i T_i v_i + tau0 sum_t K_t n_t = x`` with
    ``tau0 = 2 (1 + nu) / (1 - 2 nu)`` (the traction of the identity map). Pose with
    `somigliana_deform`.

    **Arguments:**

    - `points`: `(n, 3)` query points, inside the cage or on it. Points within `eps` of a face,
      an edge or a vertex get the limit from inside: the singular terms of the closed form take
      their exact values there and the jump of ``T`` is restored from ``sum_i T_i = I``
      (`_sc_point`). Outside, ``sum_i T_i = 0`` (free term 0). Within about 1e-10 diag of an
      edge the coordinates are accurate to about ``1e-16 / distance`` (relative to the
      diagonal): the offsets ``t - x`` round to ``eps |t - x|`` and the coordinates vary like
      ``1 / distance`` there.
    - `cage_vertices`, `triangles`: the cage, outward-oriented.
    - `nu`: Poisson ratio in `[0, 0.5)`.
    - `eps`: on-cage tolerance relative to the cage's bounding-box diagonal (default
      `1e3 * machine epsilon`).
    - `batch_size`: points evaluated at once; memory is `O(batch_size * t)`.

    **Returns:** `(T, K)`: vertex blocks `(n, c, 3, 3)` and face blocks `(n, t, 3, 3)`.
    """
    _, t_vertex, k_face = _somigliana_all(points, cage_vertices, triangles, nu, eps, batch_size)
    return t_vertex, k_face


def _somigliana_all(points, cage_vertices, triangles, nu, eps, batch_size, layout="blocks"):
    nu = check_nu(nu)
    points = jnp.asarray(points)
    cage_vertices = jnp.asarray(cage_vertices)
    dtype = floating_dtype(points, cage_vertices)
    points = points.astype(dtype)
    vertices = cage_vertices.astype(dtype)
    triangles = jnp.asarray(triangles, dtype=jnp.int32)
    faces = face_set(vertices, triangles)
    area_sq = faces.area2 * faces.area2
    g = [tuple(c / area_sq for c in vcross(faces.edge[k], faces.normal2)) for k in range(3)]
    c = vertices.shape[0]
    incidence = jax.nn.one_hot(triangles.T.reshape(-1), c, dtype=dtype)
    diag = bbox_diagonal(vertices)
    rel_eps = default_rel_eps(dtype) if eps is None else float(eps)

    def kernel(x):
        return _sc_point(x, faces, g, incidence, diag, rel_eps, nu, layout)

    work = 8 * triangles.shape[0]
    return map_points_whole_batches(kernel, points, batch_size=batch_size, work_per_point=work)


# ---------------------------------------------------------------------------------------------
# posing: boundary tractions and corotation (docs/formulas.md §7.4)


def _face_frames(vertices, triangles):
    p0, p1 = vertices[triangles[:, 0]], vertices[triangles[:, 1]]
    e1 = p1 - p0
    e1 = e1 / safe_sqrt(jnp.sum(e1 * e1, axis=1))[:, None]
    n = unit_normals(vertices, triangles)
    return jnp.stack([e1, jnp.cross(n, e1), n], axis=-1)  # columns


def _areas(vertices, triangles):
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    cr = jnp.cross(b - a, c - a)
    return 0.5 * safe_sqrt(jnp.sum(cr * cr, axis=1))


def _swept_volumes(registered, deformed, triangles):
    """Signed volume between each registered rest face and its deformed face (> 0 outward)."""
    w = [registered[triangles[:, k]] for k in range(3)]
    p = [deformed[triangles[:, k]] for k in range(3)]

    def tri(a, b, c):
        return jnp.sum(a * jnp.cross(b, c), axis=1) / 6.0

    vol = tri(p[0], p[1], p[2]) - tri(w[0], w[1], w[2])
    for k in range(3):
        a, b = k, (k + 1) % 3
        quad = [w[a], w[b], p[b], p[a]]
        centre = 0.25 * (quad[0] + quad[1] + quad[2] + quad[3])
        for j in range(4):
            vol = vol + tri(quad[j], quad[(j + 1) % 4], centre)
    return vol


def somigliana_deform(
    t_vertex: Float[ArrayLike, "n c 3 3"],
    k_face: Float[ArrayLike, "n t 3 3"] | Float[ArrayLike, "n t 3"],
    rest_vertices: Float[ArrayLike, "c 3"],
    deformed_vertices: Float[ArrayLike, "c 3"],
    triangles: Int[ArrayLike, "t 3"],
    *,
    nu: float = 0.3,
    variant: str = "global",
    blend: float = 1.0,
    bulging: float = 0.0,
) -> Float[Array, "n 3"]:
    """Deform with Somigliana coordinates (Chen et al. 2023; docs/formulas.md §7.4).

    Boundary tractions ``tau_f = 2 (h_f + nu / (1 - 2 nu) (2 s_f + h_f)) R_f n_f`` (``mu = 1``),
    projected to force balance ``sum_f A_f tau_f = 0``.

    - `variant="global"`: one similarity ``(R, s)`` registered to the deformed cage (Umeyama),
      ``x' = R [sum_i T_i R^T v'_i + sum_f K_f R^T tau_f]``, ``s_f = s``. Exact for similarity
      transforms of the cage and invariant to rigid motions.
    - `variant="local"`: per-face rotations ``R_f = R cay(blend cay(R^T r_f))`` (``r_f`` the
      rotation of the face frame, ``cay`` the Cayley map), per-vertex rotations averaged in
      Cayley space, in-plane stretch blended between the face's mean singular value and ``s``;
      ``x' = (sum_i R_i T_i R_i^T)^{-1} [sum_i R_i T_i R_i^T v'_i + sum_f R_f K_f tau_f]``.
      `blend = 0` gives the global variant.
    - `bulging` (``sigma_b``): normal stretch ``h_f = s_f exp(sigma_b^2 V_f / V_0)`` with ``V_f``
      the volume swept between the similarity-registered rest face and the deformed face and
      ``V_0 = s^3`` times the rest cage volume (scale invariant). 0 disables it.

    `k_face` is either the blocks ``K_f`` `(n, t, 3, 3)` or their products ``K_f n_f`` with the
    rest normals `(n, t, 3)` (the tractions are along ``R_f n_f``, so the pose needs nothing
    else). The blocks are rearranged into the layout a binding stores (`_deform_rows`) on every
    call: to pose many times, bind (`cagejax.bind(..., method="somigliana")`). The GEMMs run in
    the blocks' dtype (float32 storage gives float32 GEMMs; the registration, rotations and
    tractions are computed in the cage's dtype).

    Jit-able and differentiable in `deformed_vertices` (the rotation's derivative is implicit).
    """
    nu = check_nu(nu)
    _check_variant(variant)
    t_vertex, k_face = jnp.asarray(t_vertex), jnp.asarray(k_face)
    if k_face.ndim not in (3, 4) or k_face.shape[-1] != 3 or (k_face.ndim == 4 and k_face.shape[-2] != 3):
        raise ValueError(f"k_face must have shape (n, t, 3, 3) or (n, t, 3), got {k_face.shape}")
    storage = floating_dtype(t_vertex)
    t_vertex, k_face = t_vertex.astype(storage), k_face.astype(storage)
    triangles = jnp.asarray(triangles, dtype=jnp.int32)
    if k_face.ndim == 4:
        rest = jnp.asarray(rest_vertices).astype(floating_dtype(t_vertex, deformed_vertices))
        n0 = unit_normals(rest, triangles)
        k_face = jnp.einsum("ntab,tb->nta", k_face, n0.astype(storage))
    return _deform_rows(
        jnp.moveaxis(t_vertex, 1, 2), k_face.swapaxes(1, 2), None, rest_vertices, deformed_vertices,
        triangles, nu=nu, blend=float(blend) if variant == "local" else 0.0, bulging=float(bulging),
    )  # fmt: skip


def _per_face_k(variant: str, blend: float, bulging: float) -> bool:
    """Whether the pose needs the face terms ``K_f n_f`` one by one: with per-face rotations or
    tractions. Otherwise (the global variant without bulging) the tractions are ``tau R n_f``
    with one ``tau``, and only ``sum_f K_f n_f`` is used."""
    return (variant == "local" and float(blend) != 0.0) or float(bulging) != 0.0


def _deform_rows(
    t_rows: Float[Array, "n 3 c 3"],
    kn_rows: Float[Array, "n 3 t"] | None,
    kn_sum: Float[Array, "n 3"] | None,
    rest_vertices: Float[ArrayLike, "c 3"],
    deformed_vertices: Float[ArrayLike, "c 3"],
    triangles: Int[Array, "t 3"],
    *,
    nu: float,
    blend: float,
    bulging: float,
) -> Float[Array, "n 3"]:
    """The pose of `somigliana_deform` (``blend = 0``: the global variant) from the layout a
    binding stores: ``t_rows[p, a, i, b] = T_i[a, b]``, ``kn_rows[p, a, f] = (K_f n_f)_a``, or,
    without `kn_rows` (global, no bulging), only ``kn_sum = sum_f K_f n_f``.

    The per-point work is one GEMM of the stored rows against per-cage weights, which reads the
    blocks once (a vmap over deformed cages batches the weights into the GEMM's columns):

    - global: ``y = sum_i T_i (R^T v'_i)`` is ``(3 n, 3 c) @ (3 c,)``; the face term is
      ``(3 n, t) @ (t,)`` with the tractions' magnitudes, or ``tau sum_f K_f n_f`` for a
      uniform ``tau`` (force balance holds already: ``sum_f A_f n_f = 0`` on a closed cage);
      then ``x' = R y``;
    - local: ``sum_i R_i T_i R_i^T [v'_i, I]`` is ``(n, 9 c) @ (9 c, 12)`` and the face term
      ``(n, 3 t) @ (3 t, 3)``, then a 3x3 solve per point.
    """
    t_rows = jnp.asarray(t_rows)
    deformed = jnp.asarray(deformed_vertices)
    dtype = floating_dtype(t_rows, deformed)  # the per-pose cage quantities and the result
    storage = floating_dtype(t_rows)  # the GEMMs read the stored blocks as they are
    rest = jnp.asarray(rest_vertices).astype(dtype)
    deformed = deformed.astype(dtype)
    n_points, c = t_rows.shape[0], rest.shape[0]
    lam = nu / (1.0 - 2.0 * nu)

    def gemm(blocks, w):
        return (blocks @ w.astype(storage)).astype(dtype)

    r, s_g, trans = similarity_registration(rest, deformed)
    local_v = deformed @ r  # rows R^T v'_i
    if kn_rows is None:
        if blend != 0.0 or bulging != 0.0:
            raise ValueError("per-face tractions (local variant, bulging) need kn_rows")
        y = gemm(t_rows.reshape(3 * n_points, 3 * c), local_v.reshape(-1)).reshape(n_points, 3)
        tau = 2.0 * s_g * (1.0 + 3.0 * lam)
        return (y + tau * jnp.asarray(kn_sum).astype(dtype)) @ r.T

    n0 = unit_normals(rest, triangles)
    area0 = _areas(rest, triangles)
    t_count = triangles.shape[0]
    if blend == 0.0:
        r_face = jnp.broadcast_to(r, (t_count, 3, 3))
        s_f = jnp.broadcast_to(s_g, (t_count,))
    else:
        frame_rest = _face_frames(rest, triangles)
        frame_def = _face_frames(deformed, triangles)
        r_local = frame_def @ frame_rest.swapaxes(-1, -2)
        rel = jnp.einsum("ba,tbc->tac", r, r_local)  # R^T r_f
        r_face = jnp.einsum("ab,tbc->tac", r, cayley(blend * cayley(rel)))
        stretch = lipman_stretch(rest, deformed, triangles)
        ratio = _areas(deformed, triangles) / area0
        s_f = blend * 0.5 * safe_sqrt(2.0 * stretch * stretch + 2.0 * ratio) + (1.0 - blend) * s_g
    h_f = s_f
    if bulging != 0.0:
        registered = s_g * rest @ r.T + trans[None, :]
        a, b, c3 = (rest[triangles[:, k]] for k in range(3))
        vol0 = jnp.sum(a * jnp.cross(b, c3)) / 6.0 * s_g**3
        h_f = s_f * jnp.exp(bulging**2 * _swept_volumes(registered, deformed, triangles) / vol0)
    tau = 2.0 * (h_f + lam * (2.0 * s_f + h_f))
    # force balance: least change (in the A_f-weighted norm) with sum_f A_f tau_f R_f n_f = 0
    dirs = jnp.einsum("tab,tb->ta", r_face, n0)
    gram = jnp.einsum("t,ta,tb->ab", area0, dirs, dirs)
    force = jnp.einsum("t,t,ta->a", area0, tau, dirs)
    tau = tau - dirs @ jnp.linalg.solve(gram, force)

    if blend == 0.0:  # x' = R [sum_i T_i R^T v'_i + sum_f K_f n_f tau_f]
        y = gemm(t_rows.reshape(3 * n_points, 3 * c), local_v.reshape(-1))
        y = y + gemm(kn_rows.reshape(3 * n_points, t_count), tau)
        return y.reshape(n_points, 3) @ r.T

    skew = cayley(jnp.einsum("ba,tbc->tac", r, r_face))
    adjacency = jnp.sum(jax.nn.one_hot(triangles, c, dtype=dtype), axis=1)  # (t, c)
    weight = adjacency * area0[:, None]
    mean_skew = jnp.einsum("tc,tab->cab", weight, skew) / jnp.sum(weight, axis=0)[:, None, None]
    r_vertex = jnp.einsum("ab,cbd->cad", r, cayley(mean_skew))
    local_v = jnp.einsum("cba,cb->ca", r_vertex, deformed)  # R_i^T v'_i
    # weight rows in the order (b, i, d) of t_rows[p, b, i, d] = T_i[b, d]; columns 0..2:
    # sum_i R_i T_i R_i^T v'_i; columns 3..11: M = sum_i R_i T_i R_i^T (row-major)
    w_rhs = jnp.einsum("cab,cd->bcda", r_vertex, local_v).reshape(-1, 3)
    w_mat = jnp.einsum("cab,ced->bcdae", r_vertex, r_vertex).reshape(-1, 9)
    out = gemm(t_rows.reshape(n_points, -1), jnp.concatenate([w_rhs, w_mat], axis=1))
    w_k = jnp.einsum("tab,t->bta", r_face, tau).reshape(-1, 3)  # rows (b, f) of kn_rows
    rhs = out[:, :3] + gemm(kn_rows.reshape(n_points, -1), w_k)
    return _solve3(out[:, 3:].reshape(n_points, 3, 3), rhs)


def _solve3(m, b):
    """``m^{-1} b`` for stacks ``(n, 3, 3)``, ``(n, 3)`` (``m`` is near ``s I`` in the local variant)."""
    adj, det = adjugate3(m)
    return jnp.sum(adj * b[:, None, :], axis=-1) / det[:, None]


def _compute(points, cage, *, nu=0.3, variant="global", blend=1.0, bulging=0.0, eps=None, batch_size=None):
    """The arrays the pose reads, in its layout (`_deform_rows`): ``T`` by rows, and ``K_f n_f``
    by rows when the tractions vary per face, else only their sum."""
    check_nu(nu)
    _check_variant(variant)
    phi, t_rows, (kn_rows, kn_sum) = _somigliana_all(
        points, cage.vertices, cage.all_triangles, nu, eps, batch_size, layout="rows"
    )
    if _per_face_k(variant, blend, bulging):
        return {"weights": phi, "T_rows": t_rows, "KN_rows": kn_rows}
    return {"weights": phi, "T_rows": t_rows, "KN_sum": kn_sum}


def _pose(binding, deformed_vertices):
    o = binding.options_dict
    extra, cage = binding.extra, binding.cage
    if "T_rows" not in extra:  # older bindings: vertex blocks "T" (n, c, 3, 3), "KN" or "K" per face
        k = extra["KN"] if "KN" in extra else extra["K"]
        return somigliana_deform(
            extra["T"], k, cage.vertices, deformed_vertices, cage.all_triangles,
            nu=o["nu"], variant=o["variant"], blend=o["blend"], bulging=o["bulging"],
        )  # fmt: skip
    if "KN_rows" not in extra and _per_face_k(o["variant"], o["blend"], o["bulging"]):
        from .._binding import BindingError

        raise BindingError(
            "this Somigliana binding stores only sum_f K_f n_f (global variant, no bulging); its options "
            f"(variant={o['variant']!r}, blend={o['blend']}, bulging={o['bulging']}) need K_f n_f per face: "
            "bind with them"
        )
    return _deform_rows(
        extra["T_rows"], extra.get("KN_rows"), extra.get("KN_sum"), cage.vertices, deformed_vertices,
        jnp.asarray(cage.all_triangles, dtype=jnp.int32), nu=o["nu"],
        blend=float(o["blend"]) if o["variant"] == "local" else 0.0, bulging=float(o["bulging"]),
    )  # fmt: skip


register(Method(
    name="somigliana", summary="Somigliana coordinates: 3x3 vertex and face blocks from elasticity, corotational posing",
    reference="Chen, de Goes, Desbrun 2023; closed form of Thiery, Michel, Chen 2024 (Eq. 49)",
    properties=MethodProperties.of("linear_precision pointwise closed_form normal_control", "triangles", "C-inf"),
    compute=_compute, pose=_pose, options=pointwise_options(
        nu=real(0.3, 0.0, 0.5, open_high=True), variant=choice("global", ("global", "local")),
        blend=real(1.0, 0.0, 1.0), bulging=real(0.0, 0.0)),
))  # fmt: skip
