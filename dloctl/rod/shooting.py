"""Boundary-value solves of the static rod by shooting on the six unknowns (n0, m0).

- clamped–clamped: both end poses given; residual (p(L) - pL) / L and log(RL^T R(L)) (SO(3) log map);
- clamped–free: base pose given, tip force F and moment M (world frame) at s = L; residual
  (n(L) - F) / (EI/L^2) and (m(L) - M) / (EI/L). With world-frame loads n0 = F + ∫f ds is exact.

Unknowns are scaled by the characteristic force EI/L^2 and moment EI/L so that one tolerance serves a
rubber band and a steel cable. The Levenberg–Marquardt loop (forward-difference Jacobian, Marquardt
diagonal damping; Broyden secant updates between FD Jacobians for a direct solve from a guess) runs
compiled. When a direct solve fails, or when no guess is given, a continuation
follows a physical loading path from the unloaded rest shape: gravity, tip loads and the far end pose
are ramped together with an adaptive step (docs/physics.md: the zero guess can land on an unstable arch).
Every returned equilibrium meets the boundary conditions to ``tol``; otherwise ConvergenceError.

Stability (clamped–clamped): no conjugate point, i.e. det Y(s) keeps its sign on (0, L], with
Y(s) = ∂(p(s), R(s)) / ∂(n0, m0) (Till & Rucker, IEEE T-RO 2017).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numba import njit

from dloctl.errors import ConvergenceError, ParameterError
from dloctl.rod import kernels
from dloctl.rod.ivp import Gamma0, RodShape, _vec3, as_rotation, integrate
from dloctl.rod.model import RodModel, check_count, check_finite, check_positive
from dloctl.rod.so3 import exp_so3, log_into, log_so3

__all__ = [
    "solve_clamped_clamped",
    "solve_clamped_free",
    "is_stable",
    "conjugate_point_determinants",
    "DEFAULT_TOL",
]

DEFAULT_TOL = 1e-10  # scaled residual: 1e-10 L in position, 1e-10 rad in orientation
_FD_STEP = 1e-7  # forward-difference step in scaled unknowns (~sqrt(machine eps))
_MAX_REJECTIONS = 12  # rejected steps in a row (mu grown 1e12-fold) before the LM gives up
_REFRESH_GAIN = 0.5  # recompute the FD Jacobian after an accepted step whose gain ratio is below this
MODE_CLAMPED = 0
MODE_FREE = 1


@njit(cache=True)
def _residual(mode, x, scale, p0, R0, h, par, tp, tR, L, fs, ms, r, n0, m0, pe, Re, ne, me, tmp, rv):
    for i in range(3):
        n0[i] = x[i] * scale[i]
        m0[i] = x[3 + i] * scale[3 + i]
    kernels.integrate_end(p0, R0, n0, m0, h, par, pe, Re, ne, me)
    if mode == 0:
        for i in range(3):
            r[i] = (pe[i] - tp[i]) / L
        # tmp = tR^T Re
        for i in range(3):
            for j in range(3):
                tmp[i, j] = tR[0, i] * Re[0, j] + tR[1, i] * Re[1, j] + tR[2, i] * Re[2, j]
        log_into(tmp, rv)
        for i in range(3):
            r[3 + i] = rv[i]
    else:
        for i in range(3):
            r[i] = (ne[i] - tp[i]) / fs
            r[3 + i] = (me[i] - tR[0, i]) / ms
    s = 0.0
    for i in range(6):
        s += r[i] * r[i]
    return math.sqrt(s)


@njit(cache=True)
def _fd_jacobian(mode, x, r, scale, p0, R0, h, par, tp, tR, L, fs, ms, J, xt, rt, n0, m0, pe, Re, ne, me, tmp, rv):
    """Forward-difference Jacobian J (6, 6) of the residual at x (residual r already known): 6 IVPs."""
    for j in range(6):
        xt[:] = x
        dx = _FD_STEP * max(1.0, abs(x[j]))
        xt[j] += dx
        _residual(mode, xt, scale, p0, R0, h, par, tp, tR, L, fs, ms, rt, n0, m0, pe, Re, ne, me, tmp, rv)
        for i in range(6):
            J[i, j] = (rt[i] - r[i]) / dx


@njit(cache=True)
def _normal_equations(J, r, A, g):
    """A = J^T J and g = J^T r (6 x 6, in place), summed in index order."""
    for i in range(6):
        s = 0.0
        for k in range(6):
            s += J[k, i] * r[k]
        g[i] = s
        for j in range(6):
            s = 0.0
            for k in range(6):
                s += J[k, i] * J[k, j]
            A[i, j] = s


@njit(cache=True)
def _broyden_update(J, r, rt, step, hh, jh):
    """Broyden's rank-1 secant update in place: J += (r(x+h) - r(x) - J h) h^T / h^T h (``hh`` = h^T h),
    the secant information along the step h; ``jh`` is scratch."""
    for i in range(6):
        s = 0.0
        for k in range(6):
            s += J[i, k] * step[k]
        jh[i] = (rt[i] - r[i] - s) / hh
    for i in range(6):
        for k in range(6):
            J[i, k] += jh[i] * step[k]


@njit(cache=True)
def _lm(mode, x0, scale, p0, R0, h, par, tp, tR, L, fs, ms, tol, maxit, secant):
    """Levenberg–Marquardt on the 6 scaled unknowns. Returns (x, residual norm, iterations).

    An iteration is an accepted step. Marquardt damping mu diag(J^T J), mu /10 after an accepted step
    and x10 after a rejected one, at most _MAX_REJECTIONS rejections in a row. The Jacobian is a
    forward difference (6 IVPs) at the start; after that it follows Broyden's rank-1 secant updates,
    and is recomputed by finite differences only when the secant model fails (a rejected step, or an
    accepted step whose gain ratio is below _REFRESH_GAIN). A warm start then costs one FD Jacobian
    plus about one IVP per iteration instead of seven per iteration. The secant Jacobian only changes
    the path: convergence is judged on the true residual, so the accuracy is that of the full-FD version.
    """
    x = x0.copy()
    xt = np.empty(6)
    r = np.empty(6)
    rt = np.empty(6)
    J = np.empty((6, 6))
    n0 = np.empty(3)
    m0 = np.empty(3)
    pe = np.empty(3)
    ne = np.empty(3)
    me = np.empty(3)
    Re = np.empty((3, 3))
    tmp = np.empty((3, 3))
    rv = np.empty(3)
    A = np.empty((6, 6))
    g = np.empty(6)
    d = np.empty(6)
    jh = np.empty(6)
    norm = _residual(mode, x, scale, p0, R0, h, par, tp, tR, L, fs, ms, r, n0, m0, pe, Re, ne, me, tmp, rv)
    it = 0
    if maxit <= 0 or not (norm > tol and math.isfinite(norm)):
        return x, norm, it  # maxit = 0 evaluates the residual at x0 only
    # One call site each for the FD Jacobian and the trial residual: numba/LLVM inline the whole IVP
    # at every site, and each extra site costs seconds of first-call compilation.
    need_fd = True
    fresh = False  # J is a finite-difference Jacobian at x (not a secant update)
    mu = 1e-6
    rejections = 0
    while it < maxit and norm > tol:
        if need_fd:
            _fd_jacobian(
                mode, x, r, scale, p0, R0, h, par, tp, tR, L, fs, ms, J, xt, rt, n0, m0, pe, Re, ne, me, tmp, rv
            )
            fresh = True
            need_fd = False
        _normal_equations(J, r, A, g)
        for i in range(6):
            d[i] = A[i, i] + 1e-12
            A[i, i] += mu * d[i]
        step = np.linalg.solve(A, -g)
        hh = 0.0
        pred = 0.0
        for i in range(6):
            xt[i] = x[i] + step[i]
            hh += step[i] * step[i]
            pred += step[i] * (mu * d[i] * step[i] - g[i])  # |r|^2 - |r + J h|^2 predicted by the model
        nt = _residual(mode, xt, scale, p0, R0, h, par, tp, tR, L, fs, ms, rt, n0, m0, pe, Re, ne, me, tmp, rv)
        stepped_on_fd = fresh
        if secant and math.isfinite(nt) and hh > 0.0:
            _broyden_update(J, r, rt, step, hh, jh)
            fresh = False
        if math.isfinite(nt) and nt < norm:
            gain = (norm * norm - nt * nt) / pred if pred > 0.0 else 0.0
            it += 1
            rejections = 0
            x[:] = xt
            r[:] = rt
            norm = nt
            mu = max(mu / 10.0, 1e-12)
            need_fd = not secant or gain < _REFRESH_GAIN
        elif not stepped_on_fd:
            need_fd = True  # the secant model may be what failed: rebuild J before damping harder
        else:
            mu *= 10.0
            rejections += 1
            if rejections >= _MAX_REJECTIONS:
                break
    return x, norm, it


class _Problem:
    """Arrays of one shooting problem, kept together so continuation can rescale the loads."""

    def __init__(self, model: RodModel, p0: np.ndarray, R0: np.ndarray) -> None:
        self.model = model
        self.grid = model.grid
        self.p0 = p0
        self.R0 = R0
        ei = model.characteristic_bending
        L = model.length
        self.force_scale = ei / L**2
        self.moment_scale = ei / L
        self.scale = np.array([self.force_scale] * 3 + [self.moment_scale] * 3)

    def solve(
        self, mode: int, x0: np.ndarray, tp: np.ndarray, tR: np.ndarray, load: float, tol: float, maxit: int,
        secant: bool = False,
    ) -> tuple[np.ndarray, float, int]:
        """LM from ``x0``; ``secant`` enables Broyden updates of the Jacobian (warm starts only: on
        continuation paths near a bifurcation a secant step can hop to the other branch)."""
        g = self.grid
        par = g.packed if load == 1.0 else g.with_loads(load)
        x, res, it = _lm(
            mode, np.ascontiguousarray(x0, dtype=float), self.scale, self.p0, self.R0, g.h, par,
            np.ascontiguousarray(tp, dtype=float),
            np.ascontiguousarray(tR, dtype=float), self.model.length, self.force_scale, self.moment_scale,
            tol, maxit, secant,
        )
        return x, float(res), int(it)

    def gamma(self, x: np.ndarray) -> Gamma0:
        return Gamma0(self.p0, self.R0, x[:3] * self.force_scale, x[3:] * self.moment_scale)


_PATH_TOL = 1e-7  # residual accepted at intermediate continuation points (only the last uses ``tol``)


class _PathStalled(ConvergenceError):
    """A continuation path failed; ``x`` is the last equilibrium it reached (scaled unknowns)."""

    def __init__(self, message: str, residual: float, iterations: int, x: np.ndarray) -> None:
        super().__init__(message, residual, iterations)
        self.reason = message
        self.x = x


def _continuation(
    problem: _Problem,
    mode: int,
    targets: Callable[[float], tuple[np.ndarray, np.ndarray, float]],
    tol: float,
    maxit: int,
    x_start: np.ndarray | None = None,
    min_step: float = 1e-4,
    max_step: float = 0.5,
    first_guess: np.ndarray | None = None,
) -> tuple[np.ndarray, int]:
    """Follow t in [0, 1] from the solution ``x_start`` at t = 0 (default 0, the unloaded rest shape);
    ``targets(t)`` gives (tp, tR, load). Adaptive step: grows 1.5x on success, halves on failure."""
    x = np.zeros(6) if x_start is None else x_start.copy()
    t = 0.0
    dt = min(0.125, max_step)
    total = 0
    last_res = math.inf
    while t < 1.0:
        t_try = min(1.0, t + dt)
        tp, tR, load = targets(t_try)
        step_tol = tol if t_try >= 1.0 else max(tol, _PATH_TOL)
        guess = x if (first_guess is None or t > 0.0) else first_guess
        x_try, res, it = problem.solve(mode, guess, tp, tR, load, step_tol, maxit)
        total += it
        if res <= step_tol:
            x, t = x_try, t_try
            dt = min(max_step, dt * 1.5)
        else:
            last_res = res
            dt *= 0.5
            if dt < min_step:
                raise _PathStalled(f"continuation stalled at path fraction {t:.4f}", last_res, total, x)
    return x, total


def _check_pose(p: object, R: object, what: str) -> tuple[np.ndarray, np.ndarray]:
    return _vec3(f"{what} position", p), as_rotation(f"{what} rotation", R)


def _check_guess(guess: Gamma0 | np.ndarray) -> np.ndarray:
    """(n0, m0) (6,) [N, N m] of a Gamma0 or of 6 finite numbers, else ParameterError (a NaN guess
    would otherwise be dropped silently by the fallback path)."""
    if isinstance(guess, Gamma0):
        return np.concatenate([guess.n0, guess.m0])
    g6 = check_finite("guess", guess)
    if g6.size != 6:
        raise ParameterError(f"guess must be a Gamma0 or the 6 values (n0, m0), got shape {g6.shape}")
    return g6.reshape(6)


def _check_options(tol: float, max_iterations: int) -> tuple[float, int]:
    return check_positive("tol", tol), check_count("max_iterations", max_iterations)


def _rest_end(model: RodModel, p0: np.ndarray, R0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """End pose of the unloaded rod (n0 = m0 = 0, no gravity): the continuation's easy problem."""
    g = model.grid
    pe, ne, me, Re = np.empty(3), np.empty(3), np.empty(3), np.empty((3, 3))
    z = np.zeros(3)
    kernels.integrate_end(p0, R0, z, z, g.h, g.with_loads(0.0), pe, Re, ne, me)
    return pe, Re


def solve_clamped_clamped(
    model: RodModel,
    start: tuple[object, object],
    end: tuple[object, object],
    guess: Gamma0 | np.ndarray | None = None,
    *,
    tol: float = DEFAULT_TOL,
    max_iterations: int = 50,
    check_stability: bool = True,
    require_stable: bool = False,
    fallback: bool = True,
) -> RodShape:
    """Equilibrium of a rod clamped at ``start`` = (p0, R0) and ``end`` = (pL, RL) (world frame).

    Args:
        guess: a previous solution's Γ0 (its n0, m0 are used) or a 6-vector (n0, m0) [N, N m]; with no
            guess the continuation from the unloaded rod runs directly (the physical loading path).
        tol: scaled residual tolerance (position / L and orientation [rad]).
        check_stability: run the conjugate-point test and set ``shape.stable``.
        require_stable: raise ConvergenceError if the equilibrium found is unstable.
        fallback: when the guess does not converge, run the physical loading path (default); False
            raises instead (callers trying many seeds: the path's solution does not depend on the seed).
    Raises:
        ConvergenceError: no equilibrium within ``tol`` (carries residual and iterations).
    """
    p0, R0 = _check_pose(*start, "start")
    pL, RL = _check_pose(*end, "end")
    tol, max_iterations = _check_options(tol, max_iterations)
    g6 = None if guess is None else _check_guess(guess)
    problem = _Problem(model, p0, R0)
    total = 0
    x = None
    if g6 is not None:
        x0 = g6 / problem.scale
        x_try, res, it = problem.solve(MODE_CLAMPED, x0, pL, RL, 1.0, tol, max_iterations, secant=True)
        total += it
        if res <= tol:
            x = x_try
        elif not fallback:
            raise ConvergenceError("clamped-clamped solve from the guess did not converge", res, total)
    if x is None:
        x, it = _physical_path(model, problem, pL, RL, tol, max_iterations)
        total += it
    shape = integrate(model, problem.gamma(x))
    res = _final_residual_cc(shape, pL, RL)
    if not res <= tol * 10:  # the re-integration must still meet the poses (guards the compiled path)
        raise ConvergenceError("clamped-clamped solution does not meet the end pose", res, total)
    stable = is_stable(shape) if (check_stability or require_stable) else None
    if require_stable and stable is False:
        raise ConvergenceError("only an unstable equilibrium was found", res, total)
    return RodShape(model, shape.gamma0, shape.s, shape.p, shape.R, shape.n, shape.m, res, total, stable)


def elastic_energy(shape: RodShape) -> float:
    """Total potential energy [J]: strain energy of bending/torsion and shear/extension minus the work
    of the distributed loads, ∫ ½ Δuᵀ Kbt Δu + ½ Δvᵀ Kse Δv - f·p ds (trapezoid over the nodes).
    Used to rank candidate equilibria."""
    g = shape.model.grid
    Rt_m = np.einsum("nji,nj->ni", shape.R, shape.m)
    Rt_n = np.einsum("nji,nj->ni", shape.R, shape.n)
    # node k belongs to step min(k, N-1) for its properties
    idx = np.minimum(np.arange(shape.s.size), g.n - 1)
    e = 0.5 * np.sum(Rt_m**2 * g.kbt_inv[idx], axis=1) + 0.5 * np.sum(Rt_n**2 * g.kse_inv[idx], axis=1)
    e = e - np.sum(g.f[idx] * shape.p, axis=1)
    return float(np.trapezoid(e, shape.s))


def _buckling_seed(model: RodModel, problem: _Problem) -> np.ndarray:
    """The scaled (n0, m0) of the first clamped-clamped buckling mode (w ~ 1 - cos 2 pi s / L) bent
    towards gravity: axial force -4 pi^2 EI / L^2 along the base tangent, no shear, base moment along
    t0 x g (scaled units, as ``_Problem`` takes them)."""
    t0 = problem.R0[:, 2]
    gnorm = float(np.linalg.norm(model.gravity))
    gdir = model.gravity / gnorm if gnorm > 0 else -problem.R0[:, 0]
    return np.concatenate([-4.0 * math.pi**2 * t0, 4.0 * np.cross(t0, gdir)])


def _physical_path(
    model: RodModel, problem: _Problem, pL: np.ndarray, RL: np.ndarray, tol: float, maxit: int
) -> tuple[np.ndarray, int]:
    """Continuation along physical loading paths (docs/physics.md), keeping the first stable result,
    tried in the order B, A, C.

    A: the free rod sags as a cantilever under its weight (a well-posed clamped-free solve), then its
       tip is carried to (pL, RL) along a straight line and a geodesic;
    B: weightless rod at (pL, RL) solved from the first buckling mode bent towards gravity, then the
       loads ramped to 100 % in small steps;
    C: weightless far end carried from its rest pose to (pL, RL), then the loads ramped.
    If neither gives a stable equilibrium, the lowest-energy equilibrium found is returned (the caller
    reports it as unstable).
    """
    errors: list[str] = []
    best_residual = math.inf  # reported if all paths fail: the closest any path's last iterate came
    found: list[tuple[np.ndarray, RodShape]] = []
    total = 0

    def path_a() -> np.ndarray:
        nonlocal total
        cant = solve_clamped_free(model, (problem.p0, problem.R0), tol=_PATH_TOL, max_iterations=maxit)
        total += cant.iterations
        x1 = np.concatenate([cant.gamma0.n0, cant.gamma0.m0]) / problem.scale
        pc, Rc = cant.p[-1].copy(), cant.R[-1].copy()
        dp, w = pL - pc, log_so3(Rc.T @ RL)
        x, it = _continuation(
            problem, MODE_CLAMPED, lambda t: (pc + t * dp, Rc @ exp_so3(t * w), 1.0), tol, maxit, x_start=x1
        )
        total += it
        return x

    def weightless_then_loads(first: np.ndarray | None, direct: bool) -> np.ndarray:
        nonlocal total
        if direct:
            assert first is not None  # the direct solve starts from the buckling seed
            x, res, it = problem.solve(MODE_CLAMPED, first, pL, RL, 0.0, _PATH_TOL, maxit)
            if not res <= _PATH_TOL:
                raise _PathStalled("weightless solve from the buckling seed failed", res, it, x)
            total += it
        else:
            pr, Rr = _rest_end(model, problem.p0, problem.R0)
            dp, w = pL - pr, log_so3(Rr.T @ RL)
            x, it = _continuation(
                problem, MODE_CLAMPED, lambda t: (pr + t * dp, Rr @ exp_so3(t * w), 0.0), _PATH_TOL, maxit
            )
            total += it
        x, it = _continuation(problem, MODE_CLAMPED, lambda t: (pL, RL, t), tol, maxit, x_start=x, max_step=0.05)
        total += it
        return x

    seed = _buckling_seed(model, problem)

    def path_b() -> np.ndarray:
        return weightless_then_loads(seed, direct=True)

    def path_c() -> np.ndarray:
        return weightless_then_loads(None, direct=False)

    for path in (path_b, path_a, path_c):
        try:
            x = path()
        except ConvergenceError as err:
            errors.append(str(err))
            total += err.iterations
            if isinstance(err, _PathStalled):
                # residual of the requested problem (full loads, both poses) at the path's last equilibrium
                _, res_full, _ = problem.solve(MODE_CLAMPED, err.x, pL, RL, 1.0, tol, 0)
                best_residual = min(best_residual, res_full)
            continue
        shape = integrate(model, problem.gamma(x))
        if is_stable(shape):
            return x, total
        found.append((x, shape))
    if found:
        x, _ = min(found, key=lambda item: elastic_energy(item[1]))
        return x, total
    raise ConvergenceError(
        "no equilibrium found along the physical loading paths (" + "; ".join(errors) + ")", best_residual, total
    )


def _final_residual_cc(shape: RodShape, pL: np.ndarray, RL: np.ndarray) -> float:
    L = shape.model.length
    r = np.concatenate([(shape.p[-1] - pL) / L, log_so3(RL.T @ shape.R[-1])])
    return float(np.linalg.norm(r))


def solve_clamped_free(
    model: RodModel,
    start: tuple[object, object],
    tip_force: object = (0.0, 0.0, 0.0),
    tip_moment: object = (0.0, 0.0, 0.0),
    guess: Gamma0 | np.ndarray | None = None,
    *,
    tol: float = DEFAULT_TOL,
    max_iterations: int = 50,
) -> RodShape:
    """Equilibrium of a cantilever clamped at ``start`` = (p0, R0) with tip force F [N] and moment M [N m]
    (world frame, fixed direction) at s = L, under the model's gravity."""
    p0, R0 = _check_pose(*start, "start")
    F = _vec3("tip_force", tip_force)
    M = _vec3("tip_moment", tip_moment)
    tol, max_iterations = _check_options(tol, max_iterations)
    g6 = None if guess is None else _check_guess(guess)
    problem = _Problem(model, p0, R0)
    g = model.grid
    w_int = (g.f * g.h[:, None]).sum(axis=0)
    tR_of = lambda t: np.ascontiguousarray(np.vstack([t * M, np.zeros((2, 3))]))  # noqa: E731  # tip moment rides in row 0
    total = 0
    x = None
    n0_exact = (F + w_int) / problem.force_scale
    if g6 is not None:
        x0 = g6 / problem.scale
        x0[:3] = n0_exact
        x_try, res, it = problem.solve(MODE_FREE, x0, F, tR_of(1.0), 1.0, tol, max_iterations, secant=True)
        total += it
        if res <= tol:
            x = x_try
    if x is None:
        # A direct solve from zero can converge to a curled, unphysical branch of a heavy cantilever
        # (docs/physics.md), so without a guess the loads are always ramped from the unloaded rod.
        try:
            x, it = _continuation(
                problem, MODE_FREE, lambda t: (t * F, tR_of(t), t), tol, max_iterations, max_step=0.1
            )
        except _PathStalled as err:
            # report the residual of the requested loads at the last equilibrium on the path
            _, res_full, _ = problem.solve(MODE_FREE, err.x, F, tR_of(1.0), 1.0, tol, 0)
            raise ConvergenceError(f"clamped-free load {err.reason}", res_full, total + err.iterations) from None
        total += it
    shape = integrate(model, problem.gamma(x))
    r = np.concatenate([(shape.n[-1] - F) / problem.force_scale, (shape.m[-1] - M) / problem.moment_scale])
    res = float(np.linalg.norm(r))
    if not res <= tol * 10:
        raise ConvergenceError("clamped-free solution does not meet the tip loads", res, total)
    return RodShape(model, shape.gamma0, shape.s, shape.p, shape.R, shape.n, shape.m, res, total, None)


@njit(cache=True)
def _conjugate_dets(p0, R0, w0, dw, h, par, L, rel_step, out):
    """det Y at every node into ``out`` (N+1,): central differences of 2 x 6 integrations from
    (n0, m0) = w0 (6,) perturbed by +-dw[j] (one unknown at a time). Compiled: in Python, the array
    bookkeeping around the 12 IVPs cost as much as the IVPs themselves."""
    n1 = h.shape[0] + 1
    P = np.empty((2, n1, 3))
    RR = np.empty((2, n1, 3, 3))
    NN = np.empty((n1, 3))
    MM = np.empty((n1, 3))
    Y = np.empty((n1, 6, 6))
    w = np.empty(6)
    for j in range(6):
        for side in range(2):  # one call site: every site inlines the whole IVP at compile time
            w[:] = w0
            w[j] += dw[j] if side == 0 else -dw[j]
            kernels.integrate_nodes(p0, R0, w[:3], w[3:], h, par, P[side], RR[side], NN, MM)
        for k in range(n1):
            for a in range(3):
                Y[k, a, j] = (P[0, k, a] - P[1, k, a]) / (2.0 * rel_step * L)
            # rel = R+ R-^T, the world-frame increment; its small-angle vee is accurate to O(step^3)
            r21 = RR[0, k, 2, 0] * RR[1, k, 1, 0] + RR[0, k, 2, 1] * RR[1, k, 1, 1] + RR[0, k, 2, 2] * RR[1, k, 1, 2]
            r12 = RR[0, k, 1, 0] * RR[1, k, 2, 0] + RR[0, k, 1, 1] * RR[1, k, 2, 1] + RR[0, k, 1, 2] * RR[1, k, 2, 2]
            r02 = RR[0, k, 0, 0] * RR[1, k, 2, 0] + RR[0, k, 0, 1] * RR[1, k, 2, 1] + RR[0, k, 0, 2] * RR[1, k, 2, 2]
            r20 = RR[0, k, 2, 0] * RR[1, k, 0, 0] + RR[0, k, 2, 1] * RR[1, k, 0, 1] + RR[0, k, 2, 2] * RR[1, k, 0, 2]
            r10 = RR[0, k, 1, 0] * RR[1, k, 0, 0] + RR[0, k, 1, 1] * RR[1, k, 0, 1] + RR[0, k, 1, 2] * RR[1, k, 0, 2]
            r01 = RR[0, k, 0, 0] * RR[1, k, 1, 0] + RR[0, k, 0, 1] * RR[1, k, 1, 1] + RR[0, k, 0, 2] * RR[1, k, 1, 2]
            Y[k, 3, j] = (r21 - r12) / (4.0 * rel_step)
            Y[k, 4, j] = (r02 - r20) / (4.0 * rel_step)
            Y[k, 5, j] = (r10 - r01) / (4.0 * rel_step)
    for k in range(n1):
        out[k] = np.linalg.det(Y[k])


def conjugate_point_determinants(shape: RodShape, rel_step: float = 1e-5) -> np.ndarray:
    """det Y(s) at every node (N+1,), Y(s) = ∂(p(s)/L, θ(s)) / ∂(n0/(EI/L^2), m0/(EI/L)) by central
    differences (θ the world-frame rotation increment). Positive scalings leave the sign unchanged."""
    model = shape.model
    g = model.grid
    L = model.length
    ei = model.characteristic_bending
    scale = np.array([ei / L**2] * 3 + [ei / L] * 3)
    base = shape.gamma0
    out = np.empty(shape.s.size)
    # only n0 and m0 are perturbed, so the validated Γ0 arrays go to the kernel as they are
    w0 = np.concatenate([base.n0, base.m0])
    _conjugate_dets(base.p0, base.R0, w0, rel_step * scale, g.h, g.packed, float(L), float(rel_step), out)
    return out


def is_stable(shape: RodShape, skip_fraction: float = 0.02) -> bool:
    """Conjugate-point test of a clamped–clamped equilibrium: True when det Y(s) keeps one sign for
    s in (skip_fraction L, L]. The first nodes are skipped because det Y ~ s^9 there and its
    finite-difference value is round-off; a conjugate point that close to a clamp is not physical."""
    det = conjugate_point_determinants(shape)
    keep = shape.s > skip_fraction * shape.model.length
    d = det[keep]
    if d.size == 0:
        raise ParameterError("the grid is too coarse for the stability test")
    return bool(np.all(d > 0) or np.all(d < 0))
