"""Robot plugin ``der_rod``: the simulated object as a discrete elastic rod, solved by energy minimisation.

A second simulated plant, written independently of dloctl's Cosserat solver (nothing of
``dloctl.rod``'s integrators, shooting or kernels is used; only the true object's *parameters* are read
from a :class:`~dloctl.rod.RodModel`), so that the controller — which predicts with ``dloctl.rod`` — is
tested on static shapes that come from another discretisation and another solver. docs/der_rod.md has
the derivation, the verification and the measured differences to ``sim_rod``.

The rod (Bergou et al., "Discrete elastic rods", SIGGRAPH 2008, in its static form): N + 1 centreline
nodes x_i and one material-frame angle θ_j per edge e_j = x_{j+1} - x_j. Energy (world frame, SI)

    E = Σ_j ½ EA l (|e_j|/l - 1)²                                   stretching (EA stiff)
      + Σ_i Σ_{k ∈ {i-1, i}} (1 / 4l) [EIx (κb_i·d1_k - l u1*)² + EIy (κb_i·d2_k - l u2*)²]   bending
      + Σ_i (GJ / 2l) (τ_i - l u3*)²                                twisting
      - Σ_i w_i g·x_i                                               gravity

with κb_i = 2 t_{i-1} × t_i / (1 + t_{i-1}·t_i) the discrete curvature binormal at interior node i, d1_k,
d2_k = t_k × d1_k the material directors of edge k (d1 = R e1, d2 = R e2, t = R e3 in docs/physics.md's
convention, so κb·d1 and κb·d2 are the local curvatures u1, u2 paired with EIx, EIy), τ_i the angle
from d1_{i-1} parallel-transported onto edge i to d1_i about t_i (the local twist u3 = τ / l), l the rest
edge length and w_i the weight per node. Each edge's frame is d1 = cos θ a(t) + sin θ t × a(t), a(t) the
parallel transport of an anchor director to the current tangent; anchors are reset to the current
frames at every Newton iteration (the energy does not depend on the anchors, only its coordinates do).

Clamps. An end's clamped edge is *centred* on the gripper point: the first edge runs from
p0 - (l/2) t0 to p0 + (l/2) t0 with frame R0 (docs/physics.md: clamping a node plus the next edge loses
half an edge of bending and is first order; centring the clamped edge on the clamp point is second
order). So node i sits at arclength s_i = (i - ½) l, l = L / (N - 1), edge j's midpoint at s = j l,
and the N - 1 intervals between edge midpoints span [0, L]. ``task=single_arm``: s = 0 is clamped at
``context.base_pose`` and the arm holds s = L, the same two clamps.

Equilibrium: Newton's method on the free coordinates with a backtracking line search on E; gradient
analytic, Hessian by central differences of the gradient (banded: half-bandwidth 10 in the interleaved
order x_0, θ_0, x_1, θ_1, ..., so 21 colours of simultaneous perturbations), banded Cholesky (shifted
when not positive definite). A converged minimiser whose unshifted Hessian factorises is a strict local
minimum of the energy: ``shape.stable = True``. Every control cycle is warm-started from the previous
shape, carried rigidly with its two clamps, so the object follows its quasi-static branch; when it
jumps by far more than the grippers moved, the move is split (up to 4 halvings) and a jump that stays
is a snap-through, counted in ``world.snaps`` (:class:`dloctl.simrobot.BranchFollowingWorld`, shared
with ``sim_rod``, as are the grippers and the true object's factors).

Wrenches (the contract's sign): what the object exerts on each gripper, world frame, moment about the
gripper point: f = -Σ_k ∂E/∂x_k over the clamped edge's two nodes (whose weight the gripper carries)
and m = Σ_k (x_k - p) × (-∂E/∂x_k) - (∂E/∂θ) t. The same quantities as ``sim_rod``'s (n0, m0) at s = 0
and (-n(L), -m(L)) at s = L.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit
from scipy.linalg import LinAlgError, cho_solve_banded, cholesky_banded

from dloctl.contracts import PluginContext, Pose
from dloctl.errors import ConfigError, ConvergenceError, HardwareError
from dloctl.rod import RodModel
from dloctl.simrobot import BranchFollowingWorld, GripperLimits, SimulatedGrippers, TrueObjectConfig, true_object_model
from dloctl.validation import spec

__all__ = ["DerRodRobot", "DerRodConfig", "DerWorld", "DerShape", "DerRod", "ShapePoint", "solve", "true_model"]

BAND = 10  # half-bandwidth of the Hessian in the interleaved order (a bending stencil spans 11 coordinates)
COLOURS = 2 * BAND + 1  # coordinates this far apart never share an energy term: perturbed together


@dataclass
class DerRodConfig(GripperLimits, TrueObjectConfig):
    """The true object (:class:`~dloctl.simrobot.TrueObjectConfig`, as ``sim_rod``'s; no shear: a
    Kirchhoff rod), the simulated grippers' limits (:class:`~dloctl.simrobot.GripperLimits`) and the
    discretisation."""

    n_intervals: int = spec(40, ge=8, le=400, why="edges between the two clamped edges' midpoints (N - 1)")
    max_newton: int = spec(200, ge=5, le=10000, why="Newton iterations per equilibrium")


def true_model(model: RodModel, cfg: DerRodConfig) -> RodModel:
    """The true object's parameters: the controller's model with the configured factors (parameters only)."""
    return true_object_model(model, cfg, "der_rod")


# ---------------------------------------------------------------------------------------------- vectors
def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b over the last axis (broadcast), faster than np.cross for small arrays."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sum(a * b, axis=-1)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _transport(b: np.ndarray, t_from: np.ndarray, t_to: np.ndarray) -> np.ndarray:
    """Parallel transport of ``b`` (⟂ t_from) from unit tangent t_from to t_to: the rotation about
    t_from × t_to that takes t_from to t_to, in closed form b - (b·t_to) / (1 + t_from·t_to) (t_from + t_to)."""
    return b - (_dot(b, t_to) / (1.0 + _dot(t_from, t_to)))[..., None] * (t_from + t_to)


def _signed_angle(u: np.ndarray, v: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Angle from u to v (both ⟂ axis) about ``axis``, in (-π, π]."""
    return np.arctan2(_dot(_cross(u, v), axis), _dot(u, v))


# ---------------------------------------------------------------------------------------------- kernels
# Compiled loops over plain arrays (numba, cached like dloctl's own kernels). 3-vectors are tuples.
@njit(cache=True, inline="always")
def _c(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@njit(cache=True, inline="always")
def _d(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True, inline="always")
def _lin(p, a, r, b):  # p a + r b
    return (p * a[0] + r * b[0], p * a[1] + r * b[1], p * a[2] + r * b[2])


@njit(cache=True, inline="always")
def _row(m, i):
    return (m[i, 0], m[i, 1], m[i, 2])


@njit(cache=True, inline="always")
def _acc(m, i, v):
    m[i, 0] += v[0]
    m[i, 1] += v[1]
    m[i, 2] += v[2]


@njit(cache=True)
def _energy_kernel(q, aa, at, l, EA, EIx, EIy, GJ, us, wt, grad, g):
    """E at q (module doc); with ``grad`` its gradient into g (4N+3,). aa, at (N, 3): anchors; EA (N,);
    EIx, EIy, GJ (N-1,); us (N-1, 3); wt (N+1, 3) node weights [N]. The terms in the order they are
    summed: stretching (:func:`_edge_frames`), gravity, bending and twist (:func:`_bend_twist`)."""
    N = aa.shape[0]
    t = np.empty((N, 3))
    ref = np.empty((N, 3))
    d1 = np.empty((N, 3))
    d2 = np.empty((N, 3))
    le = np.empty(N)
    E = _edge_frames(q, aa, at, l, EA, t, ref, d1, d2, le)
    for i in range(N + 1):
        E -= wt[i, 0] * q[4 * i] + wt[i, 1] * q[4 * i + 1] + wt[i, 2] * q[4 * i + 2]
    gd = np.zeros((N, 3))
    gt = np.zeros((N, 3))
    E = _bend_twist(E, l, EIx, EIy, GJ, us, t, d1, d2, grad, gd, gt)
    if grad:
        _assemble_gradient(q, aa, at, l, EA, wt, t, ref, d2, le, gd, gt, g)
    return E


@njit(cache=True)
def _edge_frames(q, aa, at, l, EA, t, ref, d1, d2, le):
    """Each edge's unit tangent t, its reference director ref (the anchor a parallel-transported from the
    anchor tangent onto t), its material directors d1, d2 (ref turned by the edge's angle q[4j+3]) into
    (N, 3) rows and its length le (N,) [m], at q; returns the stretching energy Σ ½ l EA (|e|/l - 1)² [J]."""
    N = aa.shape[0]
    E = 0.0
    for j in range(N):
        e = (q[4 * j + 4] - q[4 * j], q[4 * j + 5] - q[4 * j + 1], q[4 * j + 6] - q[4 * j + 2])
        n = math.sqrt(_d(e, e))
        le[j] = n
        tj = (e[0] / n, e[1] / n, e[2] / n)
        a, a0 = _row(aa, j), _row(at, j)
        w = _d(a, tj)
        c = 1.0 + _d(a0, tj)
        r = _lin(1.0, a, -w / c, _lin(1.0, a0, 1.0, tj))
        tr = _c(tj, r)
        cs, sn = math.cos(q[4 * j + 3]), math.sin(q[4 * j + 3])
        v1 = _lin(cs, r, sn, tr)
        v2 = _lin(cs, tr, -sn, r)
        for k in range(3):
            t[j, k], ref[j, k], d1[j, k], d2[j, k] = tj[k], r[k], v1[k], v2[k]
        strain = n / l - 1.0
        E += 0.5 * l * EA[j] * strain * strain
    return E


@njit(cache=True)
def _bend_twist(E, l, EIx, EIy, GJ, us, t, d1, d2, grad, gd, gt):
    """``E`` plus the bending and twist energies of the N - 1 interior nodes [J] (returned); with ``grad``
    their gradients with respect to the edges' directors d1 (into gd) and tangents (into gt), (N, 3)."""
    N = t.shape[0]
    h = 1.0 / (2.0 * l)
    for i in range(1, N):
        k = i - 1
        A, B, D, D2, F, F2 = _row(t, k), _row(t, i), _row(d1, k), _row(d2, k), _row(d1, i), _row(d2, i)
        chi = 1.0 + _d(A, B)
        AxB = _c(A, B)
        kb = (2.0 * AxB[0] / chi, 2.0 * AxB[1] / chi, 2.0 * AxB[2] / chi)
        c1a, c2a = _d(kb, D) - l * us[k, 0], _d(kb, D2) - l * us[k, 1]
        c1b, c2b = _d(kb, F) - l * us[k, 0], _d(kb, F2) - l * us[k, 1]
        E += (EIx[k] * (c1a * c1a + c1b * c1b) + EIy[k] * (c2a * c2a + c2b * c2b)) * 0.5 * h
        sb = _d(D, B) / chi
        AB = _lin(1.0, A, 1.0, B)
        b = _lin(1.0, D, -sb, AB)  # d1_{i-1} transported onto edge i
        FxB = _c(F, B)
        xx, yy = _d(b, F), _d(b, FxB)
        ct = math.atan2(yy, xx) - l * us[k, 2]
        E += GJ[k] * ct * ct / (2.0 * l)
        if not grad:
            continue
        gk = _lin(h * EIx[k], _lin(c1a, D, c1b, F), h * EIy[k], _lin(c2a, D2, c2b, F2))
        gD = _lin(h * EIx[k] * c1a, kb, h * EIy[k] * c2a, _c(kb, A))
        gF = _lin(h * EIx[k] * c1b, kb, h * EIy[k] * c2b, _c(kb, B))
        gA = _lin(h * EIy[k] * c2a, _c(D, kb), 0.0, kb)
        gB = _lin(h * EIy[k] * c2b, _c(F, kb), 0.0, kb)
        kg = _d(kb, gk) / chi
        gA = _lin(1.0, gA, 1.0, _lin(2.0 / chi, _c(B, gk), -kg, B))
        gB = _lin(1.0, gB, 1.0, _lin(-2.0 / chi, _c(A, gk), -kg, A))
        gm = GJ[k] * ct / l / (xx * xx + yy * yy)
        gb = _lin(gm * xx, FxB, -gm * yy, F)
        gF = _lin(1.0, gF, 1.0, _lin(gm * xx, _c(B, b), -gm * yy, b))
        gB = _lin(1.0, gB, gm * xx, _c(b, F))
        pb = _d(AB, gb) / chi
        gD = _lin(1.0, gD, 1.0, _lin(1.0, gb, -pb, B))
        gB = _lin(1.0, gB, 1.0, _lin(-sb, gb, -pb, _lin(1.0, D, -sb, A)))
        gA = _lin(1.0, gA, 1.0, _lin(-sb, gb, sb * pb, B))
        _acc(gd, k, gD)
        _acc(gd, i, gF)
        _acc(gt, k, gA)
        _acc(gt, i, gB)
    return E


@njit(cache=True)
def _assemble_gradient(q, aa, at, l, EA, wt, t, ref, d2, le, gd, gt, g):
    """The gradient of E with respect to q into g (4N+3,): gravity's, and per edge the director and
    tangent gradients gd, gt (:func:`_bend_twist`) carried through the frames of :func:`_edge_frames`
    onto the edge's angle and end nodes, plus its stretching."""
    N = t.shape[0]
    g[:] = 0.0
    for i in range(N + 1):
        for c3 in range(3):
            g[4 * i + c3] = -wt[i, c3]
    for j in range(N):
        tj, r, gdj, a, a0 = _row(t, j), _row(ref, j), _row(gd, j), _row(aa, j), _row(at, j)
        g[4 * j + 3] = _d(gdj, _row(d2, j))
        cs, sn = math.cos(q[4 * j + 3]), math.sin(q[4 * j + 3])
        hv = _lin(cs, gdj, sn, _c(gdj, tj))  # through a(t): J_a^T hv, and the direct t × a term
        w = _d(a, tj)
        c = 1.0 + _d(a0, tj)
        vh = _d(_lin(1.0, a0, 1.0, tj), hv)
        gtot = _lin(1.0, _row(gt, j), 1.0, _lin(-vh / c, a, w * vh / (c * c), a0))
        gtot = _lin(1.0, gtot, 1.0, _lin(-w / c, hv, sn, _c(r, gdj)))
        pt = _d(tj, gtot)
        sE = EA[j] * (le[j] / l - 1.0)
        for c3 in range(3):
            ge = (gtot[c3] - tj[c3] * pt) / le[j] + sE * tj[c3]
            g[4 * j + 4 + c3] += ge
            g[4 * j + c3] -= ge


@njit(cache=True)
def _hessian_kernel(q, free, step, aa, at, l, EA, EIx, EIy, GJ, us, wt, ab):
    """The Hessian on the free coordinates into ab (BAND + 1, n_free), upper banded storage, by
    central differences of the gradient, the coordinates of one colour perturbed together."""
    nf = free.size
    H = np.zeros((nf, nf))
    gp = np.empty(q.size)
    gm = np.empty(q.size)
    for c in range(COLOURS):
        qp, qm = q.copy(), q.copy()
        for k in range(c, nf, COLOURS):
            qp[free[k]] += step[k]
            qm[free[k]] -= step[k]
        _energy_kernel(qp, aa, at, l, EA, EIx, EIy, GJ, us, wt, True, gp)
        _energy_kernel(qm, aa, at, l, EA, EIx, EIy, GJ, us, wt, True, gm)
        for k in range(c, nf, COLOURS):
            for r in range(max(0, k - BAND), min(nf, k + BAND + 1)):
                H[r, k] = (gp[free[r]] - gm[free[r]]) / (2.0 * step[k])
    for d in range(BAND + 1):
        for j in range(d, nf):
            ab[BAND - d, j] = 0.5 * (H[j - d, j] + H[j, j - d])


# ---------------------------------------------------------------------------------------------- the rod
class DerRod:
    """The discrete elastic rod of one object (module doc): mesh, per-node/edge properties, energy,
    gradient, Hessian and the Newton minimiser. Pure numerics: arrays in, arrays out, world frame, SI.

    Coordinates q (4N + 3,): q[4i:4i+3] = x_i [m] (i = 0..N), q[4j+3] = θ_j [rad] (j = 0..N-1).

    Args:
        model: the true object's parameters (length, EIx, EIy, GJ, EA, linear density, gravity, u*).
        n_intervals: N - 1, the edges between the clamped edges' midpoints (both ends clamped), or
            the edges from s = 0 to the free end (``free_end``).
        free_end: clamp s = 0 only (a cantilever; used by the tests). Then node N is the free end at
            s = L, l = L / (N - ½), and the last node carries half a node's weight.
    """

    def __init__(self, model: RodModel, n_intervals: int = 40, free_end: bool = False) -> None:
        L = float(model.length)
        self.L, self.free_end = L, free_end
        if free_end:
            self.N = int(n_intervals)
            self.l = L / (self.N - 0.5)
        else:
            self.N = int(n_intervals) + 1
            self.l = L / (self.N - 1)
        N, l = self.N, self.l
        self.s_nodes = (np.arange(N + 1) - 0.5) * l  # node arclengths [m]; nodes 0 and N lie in the grippers
        s_vert = self.s_nodes[1:N]  # interior nodes (bending and twist live there)
        s_edge = np.arange(N) * l  # edge midpoints

        def piece(s: np.ndarray) -> np.ndarray:
            return np.clip(np.searchsorted(model.breaks, np.clip(s, 0.0, L), side="right") - 1, 0, model.breaks.size - 2)

        kv, ke, kn = piece(s_vert), piece(s_edge), piece(self.s_nodes)
        self.EIx, self.EIy, self.GJ = (model.bending_stiffness[kv, c].astype(float) for c in range(3))
        self.EA = model.shear_stiffness[ke, 2].astype(float)
        self.u_star = model.rest_curvature[kv].astype(float)  # (N-1, 3) local [1/m]
        share = np.full(N + 1, l)  # node i carries the weight of [s_i - l/2, s_i + l/2] ∩ [0, L]
        share[0] = 0.0
        share[N] = 0.5 * l if free_end else 0.0
        self.weight = (share * model.linear_density[kn])[:, None] * np.asarray(model.gravity, dtype=float)[None, :]  # (N+1, 3) [N]
        self.gravity = np.asarray(model.gravity, dtype=float)
        self.n_q = 4 * N + 3
        self.free = np.arange(7, self.n_q if free_end else 4 * (N - 1))  # θ_1 ... (x_{N-2}, θ_{N-2}) or to the end
        # typical scales: positions by l, angles by 1 (finite-difference steps, shift, convergence)
        self.q_scale = np.tile([l, l, l, 1.0], N + 1)[: self.n_q]
        self._fd_step = 1e-5 * self.q_scale[self.free]
        self._props = (self.EA, self.EIx, self.EIy, self.GJ, np.ascontiguousarray(self.u_star), np.ascontiguousarray(self.weight))
        self._no_grad = np.empty(self.n_q)
        rows, cols = np.arange(BAND + 1)[:, None], np.arange(self.free.size)[None, :]
        sc = self.q_scale[self.free]
        self._band_scale = sc[np.clip(cols - (BAND - rows), 0, None)] * sc[cols]  # S H S in banded storage

    # ------------------------------------------------------------------ layout
    def split(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x (..., N+1, 3), θ (..., N)) views of q (..., 4N + 3)."""
        N = self.N
        pad = np.concatenate([q, np.zeros((*q.shape[:-1], 1))], axis=-1).reshape(*q.shape[:-1], N + 1, 4)
        return pad[..., :, :3], pad[..., :N, 3]

    def join(self, x: np.ndarray, th: np.ndarray) -> np.ndarray:
        N = self.N
        out = np.zeros((*x.shape[:-2], N + 1, 4))
        out[..., :, :3] = x
        out[..., :N, 3] = th
        return out.reshape(*x.shape[:-2], 4 * (N + 1))[..., : self.n_q]

    # ------------------------------------------------------------------ energy
    def energy(self, q: np.ndarray, anchor_a: np.ndarray, anchor_t: np.ndarray, grad: bool = True) -> tuple[float, np.ndarray | None]:
        """Energy E [J] and its gradient (4N+3,) at q (4N+3,).

        ``anchor_a``, ``anchor_t`` (N, 3): per edge an anchor director and the unit tangent it is
        perpendicular to; the edge's d1 is cos θ a(t) + sin θ t × a(t), a(t) the anchor transported to t.
        """
        g = np.empty(self.n_q) if grad else self._no_grad
        E = _energy_kernel(np.ascontiguousarray(q, dtype=float), anchor_a, anchor_t, self.l, *self._props, grad, g)
        return float(E), (g if grad else None)

    def frames(self, q: np.ndarray, anchor_a: np.ndarray, anchor_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(t, d1) (N, 3) each: unit tangents and first material directors of the edges."""
        x, th = self.split(q)
        t = _unit(x[1:] - x[:-1])
        ref = _unit(_transport(anchor_a, anchor_t, t))
        d1 = np.cos(th)[:, None] * ref + np.sin(th)[:, None] * _cross(t, ref)
        return t, d1

    def hessian_band(self, q: np.ndarray, anchor_a: np.ndarray, anchor_t: np.ndarray) -> np.ndarray:
        """The Hessian on the free coordinates in upper banded storage (BAND + 1, n_free) (scipy's
        ``cholesky_banded`` layout), by central differences of the analytic gradient: step 1e-5 of a
        coordinate's scale (truncation ~1e-10, rounding ~1e-11 relative)."""
        ab = np.zeros((BAND + 1, self.free.size))
        _hessian_kernel(np.ascontiguousarray(q, dtype=float), self.free, self._fd_step, anchor_a, anchor_t, self.l, *self._props, ab)
        return ab


    # ------------------------------------------------------------------ clamps and guesses
    def clamp(self, q: np.ndarray, a: np.ndarray, t0: np.ndarray, start: Pose, end: Pose | None) -> None:
        """Impose the clamped edges in place: edge 0 centred on ``start`` with frame start.R, and (both
        ends clamped) edge N-1 centred on ``end`` with frame end.R; their θ = 0, anchors = the clamp frames."""
        h = 0.5 * self.l
        x, th = self.split(q)
        x0 = np.array([start.p - h * start.R[:, 2], start.p + h * start.R[:, 2]])
        q[0:3], q[4:7], q[3] = x0[0], x0[1], 0.0
        a[0], t0[0] = start.R[:, 0], start.R[:, 2]
        if end is not None:
            N = self.N
            q[4 * (N - 1): 4 * (N - 1) + 3] = end.p - h * end.R[:, 2]
            q[4 * N: 4 * N + 3] = end.p + h * end.R[:, 2]
            q[4 * (N - 1) + 3] = 0.0
            a[N - 1], t0[N - 1] = end.R[:, 0], end.R[:, 2]

    def fresh_guess(self, start: Pose, end: Pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, anchors a, t0) of a rod of length L between two clamps, sagging towards gravity: a cubic
        Hermite curve with the clamps' tangents plus a bulge 16 u² (1 - u)² along gravity (⟂ the chord),
        its amplitude chosen so that the curve's length is L; material frames parallel-transported from
        the s = 0 clamp with the twist to the s = L clamp spread evenly."""
        L, N = self.L, self.N
        p0, t_a, pL, t_b = start.p, start.R[:, 2], end.p, end.R[:, 2]
        chord = pL - p0
        d = float(np.linalg.norm(chord))
        cdir = chord / d if d > 1e-12 else t_a
        g = self.gravity if np.linalg.norm(self.gravity) > 0 else -start.R[:, 0]
        perp = g - np.dot(g, cdir) * cdir
        if float(np.linalg.norm(perp)) < 1e-9 * max(float(np.linalg.norm(g)), 1.0):
            perp = np.cross(cdir, [1.0, 0.0, 0.0]) if abs(cdir[0]) < 0.9 else np.cross(cdir, [0.0, 1.0, 0.0])
        perp = perp / np.linalg.norm(perp)
        u = np.linspace(0.0, 1.0, 401)[:, None]
        h00, h10, h01, h11 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2
        bulge = 16.0 * u**2 * (1.0 - u) ** 2

        def curve(k: float, amp: float) -> np.ndarray:
            return h00 * p0 + h10 * k * t_a + h01 * pL + h11 * k * t_b + amp * bulge * perp

        def length(pts: np.ndarray) -> float:
            return float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))

        k = max(d, 0.3 * L)
        if length(curve(k, 0.0)) > L:  # the tangents alone make it too long: shorten them
            lo, hi = 0.0, k
            for _ in range(60):
                k = 0.5 * (lo + hi)
                lo, hi = (k, hi) if length(curve(k, 0.0)) < L else (lo, k)
            k, amp = lo, 0.0
        else:
            lo, hi = 0.0, L
            for _ in range(60):
                amp = 0.5 * (lo + hi)
                lo, hi = (amp, hi) if length(curve(k, amp)) < L else (lo, amp)
            amp = lo
        pts = curve(k, amp)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        arc *= L / arc[-1]
        s = np.clip(self.s_nodes, 0.0, L)
        x = np.stack([np.interp(s, arc, pts[:, c]) for c in range(3)], axis=1)
        q = self.join(x, np.zeros(N))
        a, t0 = np.zeros((N, 3)), np.zeros((N, 3))
        self.clamp(q, a, t0, start, None if self.free_end else end)
        x, _ = self.split(q)
        t = _unit(x[1:] - x[:-1])
        frame = start.R[:, 0].copy()
        for j in range(N):  # transport d1 along the guess
            if j > 0:
                frame = _unit(_transport(frame, t[j - 1], t[j]))
            a[j], t0[j] = frame, t[j]
        if not self.free_end:
            twist = float(_signed_angle(a[N - 1], end.R[:, 0], t[N - 1]))
            q[3: 4 * N: 4] = twist * np.arange(N) / (N - 1)
            self.clamp(q, a, t0, start, end)
        return q, a, t0

    # ------------------------------------------------------------------ minimiser
    def _factor(self, q: np.ndarray, a: np.ndarray, t0: np.ndarray) -> tuple[np.ndarray, bool]:
        """Cholesky factor of the scaled Hessian S H S at q (upper banded), and whether H itself is
        positive definite; if not, of S H S + μ I with the smallest μ = 1e-8 max diag × 10^k that factorises."""
        ab = self.hessian_band(q, a, t0) * self._band_scale
        try:
            return cholesky_banded(ab, lower=False), True
        except LinAlgError:
            pass
        mu = 1e-8 * float(np.max(np.abs(ab[BAND])))
        while True:
            shifted = ab.copy()
            shifted[BAND] += mu
            try:
                return cholesky_banded(shifted, lower=False), False
            except LinAlgError:
                mu *= 10.0

    def minimize(self, q: np.ndarray, a: np.ndarray, t0: np.ndarray, max_iter: int = 200) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, bool]:
        """Newton's method with line search from q (clamps already imposed) to a local minimum of E.

        Converged: the step the previous iteration's factor gives is below 1e-7 in scaled units
        (positions in units of l, angles in rad), so the last Hessian was computed one tiny step before
        the final point (and the last Hessian is not recomputed just to find the step tiny).

        Returns (q, a, t0, iterations, positive_definite): the anchors are the frames of the last
        iteration (θ ≈ 0 everywhere); ``positive_definite``: that last Hessian factorised without a
        shift (computed afresh at the final point if it had needed one). Raises ConvergenceError after ``max_iter``
        iterations or when no step decreases E."""
        free, sc = self.free, self.q_scale[self.free]
        alphas = 0.5 ** np.arange(16)
        q = q.copy()
        chol: np.ndarray | None = None
        pd = False
        for it in range(1, max_iter + 1):
            t, d1 = self.frames(q, a, t0)
            a, t0 = d1, t
            q[3: 4 * self.N: 4] = 0.0
            E, g = self.energy(q, a, t0)
            assert g is not None
            gs = g[free] * sc
            if chol is not None:
                dz = -cho_solve_banded((chol, False), gs)
                if float(np.max(np.abs(dz))) < 1e-7:
                    q[free] += dz * sc
                    if not pd:
                        pd = self._factor(q, a, t0)[1]  # any chart: at an equilibrium the verdict does not depend on it
                    return q, a, t0, it, pd
            chol, pd = self._factor(q, a, t0)
            dz = -cho_solve_banded((chol, False), gs)
            size = float(np.max(np.abs(dz)))
            step = dz * sc
            slope = float(np.dot(gs, dz))
            for alpha in alphas:  # backtracking (Armijo) on E
                trial = q.copy()
                trial[free] += alpha * step
                if self.energy(trial, a, t0, grad=False)[0] <= E + 1e-4 * alpha * slope:
                    q = trial
                    break
            else:
                if not (pd and size < 1e-4):  # else the Newton region, where E's rounding hides the decrease
                    raise ConvergenceError(f"der_rod: no decrease of the energy along the Newton step (iteration {it})",
                                           float(np.max(np.abs(gs))), it)
                q = q.copy()
                q[free] += step
        raise ConvergenceError(f"der_rod: no equilibrium after {max_iter} Newton iterations", float(np.max(np.abs(gs))), max_iter)

    def wrench(self, g: np.ndarray, x: np.ndarray, t: np.ndarray, edge: int, p: np.ndarray) -> np.ndarray:
        """(6,) force [N] and moment about ``p`` [N m] the rod exerts on the clamp of edge ``edge`` (module doc)."""
        gx, gth = self.split(g)
        f = -(gx[edge] + gx[edge + 1])
        m = np.cross(x[edge] - p, -gx[edge]) + np.cross(x[edge + 1] - p, -gx[edge + 1]) - gth[edge] * t[edge]
        return np.concatenate([f, m])


class ShapePoint(NamedTuple):
    """The centreline at one arclength: p (3,) [m] and the material frame R (3, 3) there (world frame)."""

    p: np.ndarray
    R: np.ndarray


@dataclass(frozen=True, eq=False)
class DerShape:
    """An equilibrium of the discrete rod (world frame, SI).

    Attributes:
        s: (N+1,) arclengths of the rows of ``p`` [m]: 0, the interior nodes (i - ½) l, L.
        p: (N+1, 3) centreline: the s = 0 clamp point, the interior nodes, the s = L clamp point.
        t, d1: (N, 3) edge tangents and first directors; edge j's midpoint is at s = j l.
        q, anchor_a, anchor_t: the solver's coordinates (warm starts); start, end: the clamps' poses.
        energy: E [J]; iterations: Newton iterations; stable: True when the minimiser converged with a
            positive-definite Hessian (a strict local minimum); wrenches: (2, 6) what the object exerts on
            the s = 0 and s = L clamps (force [N], moment about the clamp point [N m]), world frame.
    """

    s: np.ndarray
    p: np.ndarray
    t: np.ndarray
    d1: np.ndarray
    q: np.ndarray
    anchor_a: np.ndarray
    anchor_t: np.ndarray
    start: Pose
    end: Pose
    energy: float
    iterations: int
    stable: bool
    wrenches: np.ndarray
    edge_length: float

    def at(self, s: float) -> ShapePoint:
        """Centreline point at arclength s in [0, L] (linear in s between rows of ``p``) and the frame
        of the edge containing s."""
        L = float(self.s[-1])
        s = min(max(float(s), 0.0), L)
        p = np.array([np.interp(s, self.s, self.p[:, c]) for c in range(3)])
        j = min(int(round(s / self.edge_length)), self.t.shape[0] - 1)
        t, d1 = self.t[j], self.d1[j]
        return ShapePoint(p, np.column_stack([d1, np.cross(t, d1), t]))

    def points(self, s: np.ndarray) -> np.ndarray:
        """(k, 3) centreline points at arclengths ``s`` [m] (linear interpolation in s)."""
        s = np.clip(np.asarray(s, dtype=float), 0.0, float(self.s[-1]))
        return np.stack([np.interp(s, self.s, self.p[:, c]) for c in range(3)], axis=1)


def solve(rod: DerRod, start: Pose, end: Pose, guess: DerShape | None = None, max_iter: int = 200) -> DerShape:
    """The rod's equilibrium between the clamps ``start`` (s = 0) and ``end`` (s = L; ignored for a
    free end), by :meth:`DerRod.minimize` from ``guess`` carried rigidly with its clamps
    (:func:`_carried`), or without a guess from :meth:`DerRod.fresh_guess` (a curve sagging towards
    gravity). (A linear predictor -H⁻¹ g with the guess's Hessian was tried and is worse: a clamp's
    translation excites the rod's soft modes through the clamped edge's rotation, and the predicted
    shape lands tens of mm away.)"""
    q, a, t0 = rod.fresh_guess(start, end) if guess is None else _carried(rod, guess, start, end)
    rod.clamp(q, a, t0, start, None if rod.free_end else end)
    q, a, t0, its, pd = rod.minimize(q, a, t0, max_iter)
    return _shape(rod, q, a, t0, start, end, its, pd)


def _carried(rod: DerRod, guess: DerShape, start: Pose, end: Pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The guess moved with its clamps: node i by the blend (1 - σ) T_0 + σ T_L of the two clamps'
    rigid motions, σ = s_i / L; directors likewise, then re-orthogonalised to the new tangents."""
    x, _ = rod.split(guess.q)
    sig = np.clip(rod.s_nodes / rod.L, 0.0, 1.0)[:, None]
    R0, RL = start.R @ guess.start.R.T, end.R @ guess.end.R.T
    x0 = (x - guess.start.p) @ R0.T + start.p
    xL = (x - guess.end.p) @ RL.T + end.p
    xn = (1.0 - sig) * x0 + sig * xL
    t = _unit(xn[1:] - xn[:-1])
    se = 0.5 * (sig[1:] + sig[:-1])
    d1 = (1.0 - se) * (guess.d1 @ R0.T) + se * (guess.d1 @ RL.T)
    d1 = _unit(d1 - _dot(d1, t)[:, None] * t)
    return rod.join(xn, np.zeros(rod.N)), d1, t


def _shape(rod: DerRod, q: np.ndarray, a: np.ndarray, t0: np.ndarray, start: Pose, end: Pose, its: int, pd: bool) -> DerShape:
    E, g = rod.energy(q, a, t0)
    assert g is not None
    x, _ = rod.split(q)
    t, d1 = rod.frames(q, a, t0)
    N = rod.N
    if rod.free_end:
        s = np.concatenate([[0.0], rod.s_nodes[1:]])
        p = np.vstack([start.p, x[1:]])
        w = np.vstack([rod.wrench(g, x, t, 0, start.p), np.zeros(6)])
    else:
        s = np.concatenate([[0.0], rod.s_nodes[1:N], [rod.L]])
        p = np.vstack([start.p, x[1:N], end.p])
        w = np.vstack([rod.wrench(g, x, t, 0, start.p), rod.wrench(g, x, t, N - 1, end.p)])
    return DerShape(s, p, t, d1, q, a, t0, start, end, float(E), its, pd, w, rod.l)


class DerWorld(BranchFollowingWorld[DerShape]):
    """The true object between its clamps (``SimulatedWorld``; world frame, SI): ``arms`` = 2: s = 0 and
    s = L follow grippers 0 and 1; ``arms`` = 1: s = 0 clamped at ``base_pose``, gripper 0 holds s = L.
    Branch following (module doc): :class:`~dloctl.simrobot.BranchFollowingWorld`."""

    plugin = "der_rod"

    def __init__(self, model: RodModel, marker_s: np.ndarray, arms: int, base_pose: Pose | None, n_intervals: int = 40,
                 max_newton: int = 200) -> None:
        super().__init__(model, marker_s, arms, base_pose)
        self.rod = DerRod(model, n_intervals)
        self.max_newton = max_newton

    def _solve(self, start: Pose, end: Pose, guess: DerShape | None) -> DerShape:
        """A stable equilibrium between the two clamps: Newton from ``guess`` (carried with its clamps) or
        from a sagging initial curve. Raises ConvergenceError."""
        return solve(self.rod, start, end, guess, self.max_newton)

    def markers(self) -> np.ndarray:
        """True marker positions (n_c, 3) [m]: the centreline at ``marker_s``, linear between nodes."""
        return self.markers_of(self.placed())

    def markers_of(self, shape: DerShape) -> np.ndarray:
        """Where ``shape`` puts the true markers (n_c, 3) [m] (linear between nodes)."""
        return shape.points(self.marker_s)


class DerRodRobot(SimulatedGrippers):
    """Simulated grippers (:class:`~dloctl.simrobot.SimulatedGrippers`, as ``sim_rod``'s) driving a
    :class:`DerWorld`; the object re-settles every command."""

    Config = DerRodConfig
    plugin = "der_rod"

    def __init__(self, config: DerRodConfig, context: PluginContext) -> None:
        self.config = config
        if context.arms not in (1, 2):
            raise ConfigError(f"robot der_rod: arms must be 1 or 2, got {context.arms!r}")
        if context.arms == 1 and context.base_pose is None:
            raise ConfigError("robot der_rod: one arm needs the s = 0 clamp pose (task.base_pose)")
        super().__init__(config, context.arms)
        if not (8 <= int(config.n_intervals) <= 400) or int(config.n_intervals) != config.n_intervals:
            raise ConfigError(f"robot.params.n_intervals must be an integer in [8, 400], got {config.n_intervals!r}")
        self.world = DerWorld(true_model(context.model, config), context.marker_s, context.arms, context.base_pose,
                              int(config.n_intervals), int(config.max_newton))
        if context.initial_poses is not None:
            self.place(context.initial_poses)

    # ------------------------------------------------------------------ simulation only
    def place(self, poses: list[Pose]) -> None:
        """Put the grippers at ``poses`` (one per arm) and settle the object there from scratch."""
        self._place_grippers(poses)
        self.world.reset()
        start, end = self.world.end_poses(self._poses)
        try:
            self.world.settle(start, end)
        except ConvergenceError as err:
            raise ConfigError(f"robot der_rod: no equilibrium of the object between the given poses: {err}") from None

    # ------------------------------------------------------------------ Robot protocol
    def command(self, twists: np.ndarray, dt_s: float) -> None:
        """Follow the twists (world frame) for ``dt_s`` [s] under the speed and acceleration limits, then
        settle the object. Raises HardwareError if the object has no equilibrium there."""
        self._move_grippers(twists, dt_s)
        start, end = self.world.end_poses(self._poses)
        try:
            self.world.settle(start, end)
        except ConvergenceError as err:
            raise HardwareError(f"simulated object (der_rod) has no equilibrium at the commanded poses: {err}") from None

    def wrenches(self) -> np.ndarray | None:
        """(n_arms, 6) force [N] and moment about the gripper point [N m] the object exerts on each
        gripper, world frame (module doc), or None before placement."""
        shape = self.world.shape
        if shape is None:
            return None
        w = shape.wrenches.copy()
        return w if self.arms == 2 else w[1:]
