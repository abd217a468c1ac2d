"""Rod model: geometry, stiffness, weight and rest strains of a Cosserat rod, and its integration grid.

Conventions (SI units throughout):
- arclength s in [0, L] [m]; the local frame's z axis is the rod's tangent at rest, x and y span the
  cross-section (for a rectangle, x along the width w and y along the height h);
- Kse = diag(GA, GA, EA) [N], Kbt = diag(EIx, EIy, GJ) [N m^2], both in the local frame;
- distributed force f = linear density x gravity [N/m] in the world frame, distributed moment l [N] (0);
- rest strains v* (default e3) and u* (rest curvature [1/m], default 0) in the local frame.

A model is a stack of pieces with piecewise-constant properties (heterogeneous objects); a homogeneous rod
is one piece. The integration grid puts a node on every piece boundary, so each step sees constant
properties and the fixed-step integrator keeps its order.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from functools import cached_property, lru_cache
from typing import Any

import numpy as np
from numba import njit

from dloctl.errors import ParameterError

__all__ = ["RodModel", "RodGrid", "GridLayout", "check_positive", "check_finite", "check_count"]

DEFAULT_GRAVITY = (0.0, 0.0, -9.81)
DEFAULT_SEGMENTS = 100
LAYOUT_CACHE_SIZE = 64  # distinct (length, breaks, n_segments) layouts kept: a trial uses a handful


def _all_finite(arr: np.ndarray) -> bool:
    """All entries finite: one sum decides (NaN or inf as soon as an entry is) unless it overflowed
    (then the exact elementwise test); a third of ``np.all(np.isfinite(arr))`` on small arrays."""
    return math.isfinite(float(arr.sum())) or bool(np.all(np.isfinite(arr)))


def check_finite(name: str, value: object) -> np.ndarray:
    """Return ``value`` as a float array, or raise ParameterError naming ``name`` if any entry is NaN/inf."""
    arr = np.asarray(value, dtype=float)
    if not _all_finite(arr):
        raise ParameterError(f"{name} must be finite, got {np.array2string(arr, precision=6)}")
    return arr


def check_positive(name: str, value: float) -> float:
    """Return ``value`` as float, or raise ParameterError if it is not a finite number > 0."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"{name} must be a positive number, got {value!r}") from None
    if not math.isfinite(v) or v <= 0.0:
        raise ParameterError(f"{name} must be a positive finite number, got {v!r}")
    return v


def check_count(name: str, value: object) -> int:
    """Return ``value`` as an int >= 1, or raise ParameterError naming ``name`` (2.5, NaN, 0 refused:
    a silently truncated n_segments would change the integrator's accuracy)."""
    try:
        v = float(value)  # type: ignore[arg-type]  # anything float() refuses is reported below
    except (TypeError, ValueError):
        raise ParameterError(f"{name} must be a positive integer, got {value!r}") from None
    if isinstance(value, bool) or not math.isfinite(v) or v != math.floor(v) or v < 1:
        raise ParameterError(f"{name} must be a positive integer, got {value!r}")
    return int(v)


def _profile_factors(factors: object, pieces: int) -> np.ndarray:
    """``factors`` as ``pieces`` positive finite numbers (an array), or ParameterError."""
    fac = check_finite("profile factors", factors)
    fl = fac.tolist() if fac.ndim == 1 else None
    if fac.size != pieces or fl is None or min(fl, default=1.0) <= 0:
        raise ParameterError(f"profile factors must be {pieces} positive numbers, got {fac}")
    return fac


def _checked_options(changes: dict[str, object]) -> dict[str, np.ndarray]:
    """``rest_curvature`` (already broadcast to the model's (P, 3)) and ``gravity`` of
    :meth:`RodModel.with_options`, validated exactly as ``__post_init__`` would (same messages)."""
    out: dict[str, np.ndarray] = {}
    if "rest_curvature" in changes:
        out["rest_curvature"] = check_finite("rest_curvature", changes["rest_curvature"])
    if "gravity" in changes:
        g = check_finite("gravity", changes["gravity"])
        if g.shape != (3,):
            raise ParameterError(f"gravity must be a 3-vector, got {changes['gravity']!r}")
        out["gravity"] = g
    return out


def _shear_modulus(youngs_modulus: float, poisson_ratio: float | None, shear_modulus: float | None) -> float:
    if shear_modulus is not None:
        if poisson_ratio is not None:
            raise ParameterError("give either poisson_ratio or shear_modulus, not both")
        return check_positive("shear_modulus", shear_modulus)
    if poisson_ratio is None:
        raise ParameterError("poisson_ratio or shear_modulus is required")
    nu = float(poisson_ratio)
    if not math.isfinite(nu) or not (-1.0 < nu <= 0.5):
        raise ParameterError(f"poisson_ratio must be in (-1, 0.5], got {nu!r}")
    return youngs_modulus / (2.0 * (1.0 + nu))


@dataclass(frozen=True, eq=False)
class GridLayout:
    """Where a model's integration steps lie: a pure function of (length, breaks, n_segments), shared by
    every model with that arclength structure (a scaled or profiled copy, the next cycle's rebuild).

    Attributes (N = number of steps; shared by models, so never written; ``piece`` is read-only):
        s: (N+1,) node arclengths [m]; h: (N,) step lengths [m]; piece: (N,) int64 index of the piece
        each step lies in.
    """

    s: np.ndarray
    h: np.ndarray
    piece: np.ndarray


@lru_cache(maxsize=LAYOUT_CACHE_SIZE)
def _layout(length: float, n_segments: int, breaks: bytes) -> GridLayout:
    """The layout of ``n_segments`` steps over pieces with boundaries ``breaks`` (float64 bytes) [m]:
    steps spread by piece length, a node on every break, at least one step per piece."""
    b = np.frombuffer(breaks, dtype=float)
    lengths = np.diff(b)
    p = lengths.size
    n = max(n_segments, p)
    counts = np.maximum(1, np.round(lengths / length * n).astype(int))
    while counts.sum() > n:  # keep exactly n steps: trim the coarsest-resolved... longest steps first
        counts[np.argmax(counts)] -= 1
    while counts.sum() < n:
        counts[np.argmax(lengths / counts)] += 1
    s = [0.0]
    piece_of_step: list[int] = []
    for i in range(p):
        nodes = np.linspace(b[i], b[i + 1], counts[i] + 1)[1:]
        s.extend(nodes.tolist())
        piece_of_step.extend([i] * counts[i])
    s_arr = np.array(s)
    s_arr[-1] = length
    layout = GridLayout(s=s_arr, h=np.diff(s_arr), piece=np.array(piece_of_step, dtype=np.int64))
    # s and h stay writeable arrays: the kernels are compiled for those (a read-only h is another numba
    # signature, compiled again); nothing writes them (a shape's s is its grid's s, as it always was)
    layout.piece.flags.writeable = False
    return layout


@dataclass(frozen=True, eq=False)
class RodGrid:
    """Fixed integration grid of a model: ``n`` steps, constant properties within each step.

    ``layout`` is the steps' placement (shared between models, never written); ``packed`` (N, 18) the
    per-step properties the kernels read: [kse_inv, kbt_inv, v_star, u_star, f, l], where (N = number
    of steps) kse_inv, kbt_inv: (N, 3) inverse diagonal stiffnesses [1/N], [1/(N m^2)]; v_star, u_star:
    (N, 3) rest strains (local frame); f, l: (N, 3) distributed force [N/m] and moment [N] (world
    frame). Each block is also an attribute of its own (a contiguous copy, made when first read).
    """

    layout: GridLayout
    packed: np.ndarray

    @property
    def s(self) -> np.ndarray:
        """(N+1,) node arclengths [m] (shared: never write it)."""
        return self.layout.s

    @property
    def h(self) -> np.ndarray:
        """(N,) step lengths [m] (shared: never write it)."""
        return self.layout.h

    @property
    def n(self) -> int:
        return int(self.layout.h.shape[0])

    @cached_property
    def kse_inv(self) -> np.ndarray:
        return np.ascontiguousarray(self.packed[:, 0:3])

    @cached_property
    def kbt_inv(self) -> np.ndarray:
        return np.ascontiguousarray(self.packed[:, 3:6])

    @cached_property
    def v_star(self) -> np.ndarray:
        return np.ascontiguousarray(self.packed[:, 6:9])

    @cached_property
    def u_star(self) -> np.ndarray:
        return np.ascontiguousarray(self.packed[:, 9:12])

    @cached_property
    def f(self) -> np.ndarray:
        return np.ascontiguousarray(self.packed[:, 12:15])

    @cached_property
    def l(self) -> np.ndarray:  # noqa: E743  # the paper's name for the distributed moment
        return np.ascontiguousarray(self.packed[:, 15:18])

    def with_loads(self, factor: float) -> np.ndarray:
        """``packed`` with f and l multiplied by ``factor`` (load continuation)."""
        out = self.packed.copy()
        out[:, 12:18] *= factor
        return out

    def locate(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Step index (int64) and offset into that step [m] for each arclength in ``s`` (in [0, L])."""
        s = np.atleast_1d(np.asarray(s, dtype=float))
        grid_s = self.layout.s
        idx = np.searchsorted(grid_s, s, side="right") - 1
        idx = np.clip(idx, 0, self.n - 1).astype(np.int64)
        return idx, s - grid_s[idx]


@dataclass(frozen=True, eq=False)
class RodModel:
    """A static Cosserat rod: piecewise-constant properties over ``n_pieces`` pieces.

    Build one with :meth:`circular`, :meth:`rectangular` or :meth:`from_stiffness`; combine pieces with
    :meth:`concatenate`, rescale stiffness with :meth:`scaled`.

    Attributes:
        length: L [m].
        breaks: (P+1,) piece boundaries, 0 = breaks[0] < ... < breaks[P] = L [m].
        shear_stiffness: (P, 3) diag(GA, GA, EA) per piece [N].
        bending_stiffness: (P, 3) diag(EIx, EIy, GJ) per piece [N m^2].
        linear_density: (P,) mass per length [kg/m].
        rest_strain: (P, 3) v* per piece (local frame, dimensionless).
        rest_curvature: (P, 3) u* per piece (local frame) [1/m].
        gravity: (3,) gravity vector, world frame [m/s^2].
        distributed_moment: (3,) l, world frame [N m/m].
        n_segments: number of integration steps over [0, L].
    """

    length: float
    breaks: np.ndarray
    shear_stiffness: np.ndarray
    bending_stiffness: np.ndarray
    linear_density: np.ndarray
    rest_strain: np.ndarray
    rest_curvature: np.ndarray
    gravity: np.ndarray = field(default_factory=lambda: np.array(DEFAULT_GRAVITY))
    distributed_moment: np.ndarray = field(default_factory=lambda: np.zeros(3))
    n_segments: int = DEFAULT_SEGMENTS

    def __post_init__(self) -> None:
        check_positive("length", self.length)
        object.__setattr__(self, "n_segments", check_count("n_segments", self.n_segments))
        b = check_finite("breaks", self.breaks)
        if b.ndim != 1 or b.size < 2 or np.any(np.diff(b) <= 0) or b[0] != 0.0 or abs(b[-1] - self.length) > 1e-12 * self.length:
            raise ParameterError(f"breaks must increase strictly from 0 to length={self.length}, got {b}")
        p = b.size - 1
        for name in ("shear_stiffness", "bending_stiffness", "rest_strain", "rest_curvature"):
            arr = check_finite(name, getattr(self, name))
            if arr.shape != (p, 3):
                raise ParameterError(f"{name} must have shape ({p}, 3), got {arr.shape}")
        for name, arr in (("shear_stiffness", self.shear_stiffness), ("bending_stiffness", self.bending_stiffness)):
            bad = np.asarray(arr) <= 0
            if np.any(bad):
                raise ParameterError(f"{name} must be positive, got {np.asarray(arr)[bad][0]!r}")
        rho = check_finite("linear_density", self.linear_density)
        if rho.shape != (p,) or np.any(rho < 0):
            raise ParameterError(f"linear_density must be ({p},) and >= 0, got {rho}")
        if check_finite("gravity", self.gravity).shape != (3,):
            raise ParameterError(f"gravity must be a 3-vector, got {self.gravity!r}")
        if check_finite("distributed_moment", self.distributed_moment).shape != (3,):
            raise ParameterError(f"distributed_moment must be a 3-vector, got {self.distributed_moment!r}")

    # ----------------------------------------------------------------- constructors
    @classmethod
    def from_stiffness(
        cls,
        length: float,
        *,
        bending_stiffness: Sequence[float] | float,
        torsional_stiffness: float,
        axial_stiffness: float,
        shear_stiffness: float | None = None,
        linear_density: float = 0.0,
        gravity: Sequence[float] = DEFAULT_GRAVITY,
        rest_curvature: Sequence[float] = (0.0, 0.0, 0.0),
        rest_strain: Sequence[float] = (0.0, 0.0, 1.0),
        n_segments: int = DEFAULT_SEGMENTS,
    ) -> RodModel:
        """A homogeneous rod from measured stiffness values (composite cables).

        Args:
            bending_stiffness: EI [N m^2], one value (isotropic) or (EIx, EIy).
            torsional_stiffness: GJ [N m^2]. axial_stiffness: EA [N].
            shear_stiffness: GA [N]; default EA / 3 (an incompressible solid, nu = 0.5).
            linear_density: mass per length [kg/m].
        """
        L = check_positive("length", length)
        ei = np.atleast_1d(np.asarray(bending_stiffness, dtype=float))
        if ei.size == 1:
            ei = np.repeat(ei, 2)
        if ei.size != 2:
            raise ParameterError(f"bending_stiffness must be EI or (EIx, EIy), got {bending_stiffness!r}")
        eix = check_positive("bending_stiffness[0] (EIx)", ei[0])
        eiy = check_positive("bending_stiffness[1] (EIy)", ei[1])
        gj = check_positive("torsional_stiffness", torsional_stiffness)
        ea = check_positive("axial_stiffness", axial_stiffness)
        ga = ea / 3.0 if shear_stiffness is None else check_positive("shear_stiffness", shear_stiffness)
        rho = float(linear_density)
        if not math.isfinite(rho) or rho < 0:
            raise ParameterError(f"linear_density must be >= 0, got {linear_density!r}")
        return cls(
            length=L,
            breaks=np.array([0.0, L]),
            shear_stiffness=np.array([[ga, ga, ea]]),
            bending_stiffness=np.array([[eix, eiy, gj]]),
            linear_density=np.array([rho]),
            rest_strain=check_finite("rest_strain", rest_strain).reshape(1, 3),
            rest_curvature=check_finite("rest_curvature", rest_curvature).reshape(1, 3),
            gravity=check_finite("gravity", gravity),
            n_segments=check_count("n_segments", n_segments),
        )

    @classmethod
    def circular(
        cls,
        length: float,
        radius: float,
        youngs_modulus: float,
        poisson_ratio: float | None = None,
        density: float = 0.0,
        *,
        shear_modulus: float | None = None,
        **kwargs: object,
    ) -> RodModel:
        """A homogeneous isotropic rod of circular section: A = pi r^2, I = pi r^4 / 4, J = 2 I.

        Args: length [m], radius [m], youngs_modulus E [Pa], poisson_ratio nu in (-1, 0.5] or
        shear_modulus G [Pa], density [kg/m^3]; other keywords as :meth:`from_stiffness`.
        """
        r = check_positive("radius", radius)
        E = check_positive("youngs_modulus", youngs_modulus)
        G = _shear_modulus(E, poisson_ratio, shear_modulus)
        rho = check_finite("density", density)
        if rho < 0:
            raise ParameterError(f"density must be >= 0, got {density!r}")
        A = math.pi * r * r
        inertia = math.pi * r**4 / 4.0
        return cls.from_stiffness(
            length,
            bending_stiffness=E * inertia,
            torsional_stiffness=G * 2.0 * inertia,
            axial_stiffness=E * A,
            shear_stiffness=G * A,
            linear_density=float(rho) * A,
            **kwargs,  # type: ignore[arg-type]  # forwarded keywords are typed by from_stiffness
        )

    @classmethod
    def rectangular(
        cls,
        length: float,
        width: float,
        height: float,
        youngs_modulus: float,
        poisson_ratio: float | None = None,
        density: float = 0.0,
        *,
        shear_modulus: float | None = None,
        **kwargs: object,
    ) -> RodModel:
        """A homogeneous rod of rectangular section w x h (x along w, y along h).

        EIx = E w h^3 / 12, EIy = E h w^3 / 12; torsion constant of a rectangle (Roark, Table 10.7):
        J = a b^3 (1/3 - 0.21 (b/a) (1 - (b/a)^4 / 12)) with a = max(w, h), b = min(w, h).
        """
        w = check_positive("width", width)
        h = check_positive("height", height)
        E = check_positive("youngs_modulus", youngs_modulus)
        G = _shear_modulus(E, poisson_ratio, shear_modulus)
        rho = float(check_finite("density", density))
        if rho < 0:
            raise ParameterError(f"density must be >= 0, got {density!r}")
        a, b = max(w, h), min(w, h)
        J = a * b**3 * (1.0 / 3.0 - 0.21 * (b / a) * (1.0 - (b / a) ** 4 / 12.0))
        A = w * h
        return cls.from_stiffness(
            length,
            bending_stiffness=(E * w * h**3 / 12.0, E * h * w**3 / 12.0),
            torsional_stiffness=G * J,
            axial_stiffness=E * A,
            shear_stiffness=G * A,
            linear_density=rho * A,
            **kwargs,  # type: ignore[arg-type]  # forwarded keywords are typed by from_stiffness
        )

    @classmethod
    def concatenate(cls, pieces: Sequence[RodModel], n_segments: int | None = None) -> RodModel:
        """A heterogeneous rod made of ``pieces`` end to end (gravity and l taken from the first)."""
        if not pieces:
            raise ParameterError("concatenate needs at least one piece, got none")
        breaks = [0.0]
        for piece in pieces:
            breaks.extend((breaks[-1] + piece.breaks[1:]).tolist())
        first = pieces[0]
        return cls(
            length=float(breaks[-1]),
            breaks=np.array(breaks),
            shear_stiffness=np.vstack([p.shear_stiffness for p in pieces]),
            bending_stiffness=np.vstack([p.bending_stiffness for p in pieces]),
            linear_density=np.concatenate([p.linear_density for p in pieces]),
            rest_strain=np.vstack([p.rest_strain for p in pieces]),
            rest_curvature=np.vstack([p.rest_curvature for p in pieces]),
            gravity=first.gravity.copy(),
            distributed_moment=first.distributed_moment.copy(),
            n_segments=check_count("n_segments", n_segments if n_segments is not None else first.n_segments),
        )

    # ----------------------------------------------------------------- variants
    def scaled(
        self,
        *,
        bending: float | Sequence[float] = 1.0,
        torsion: float = 1.0,
        axial: float = 1.0,
        shear: float = 1.0,
    ) -> RodModel:
        """A copy with stiffness multiplied: ``bending`` scales EIx and EIy (or (fx, fy) each), ``torsion``
        GJ, ``axial`` EA, ``shear`` GA."""
        if isinstance(bending, tuple) and len(bending) == 2:  # the estimators' per-cycle case, without numpy
            fb: Sequence[float] | np.ndarray = (float(bending[0]), float(bending[1]))
        else:
            fb = np.atleast_1d(np.asarray(bending, dtype=float))
            fb = np.repeat(fb, 2) if fb.size == 1 else fb
        factors_bt = np.array([fb[0], fb[1], float(torsion)])
        factors_se = np.array([float(shear), float(shear), float(axial)])
        for name, val in zip(("bending_x", "bending_y", "torsion"), factors_bt, strict=False):
            check_positive(f"stiffness factor {name}", val)
        for name, val in zip(("shear", "shear", "axial"), factors_se, strict=False):
            check_positive(f"stiffness factor {name}", val)
        return self._derived(bending_stiffness=self.bending_stiffness * factors_bt, shear_stiffness=self.shear_stiffness * factors_se)

    def with_profile(self, breaks: Sequence[float], factors: Sequence[float]) -> RodModel:
        """A heterogeneous copy of a homogeneous rod: stiffness (all components) multiplied by
        ``factors[i]`` on ``[breaks[i], breaks[i+1]]``; ``breaks`` from 0 to L."""
        if self.breaks.size != 2:
            raise ParameterError("with_profile applies to a homogeneous (one-piece) model")
        b = check_finite("profile breaks", breaks)
        fac = _profile_factors(factors, b.size - 1)
        p = fac.size
        self._check_profile_breaks(b)
        column = fac[:, None]
        return self._derived(
            trusted=("breaks", "linear_density", "rest_strain", "rest_curvature"),  # checked, or valid ones repeated
            breaks=b,
            # one piece (1, 3) broadcast over the p rows: the products np.repeat(...) * column gives
            shear_stiffness=self.shear_stiffness * column,
            bending_stiffness=self.bending_stiffness * column,
            linear_density=np.repeat(self.linear_density, p),
            rest_strain=np.repeat(self.rest_strain, p, axis=0),
            rest_curvature=np.repeat(self.rest_curvature, p, axis=0),
        )

    def profiled(self, breaks: Sequence[float], factors: Sequence[float], bending: tuple[float, float] = (1.0, 1.0),
                 torsion: float = 1.0, rest_curvature: np.ndarray | None = None) -> RodModel:
        """``scaled(bending=bending, torsion=torsion).with_profile(breaks, factors)``, then ``rest_curvature``
        (local frame [1/m]) added to every piece's (None: none), built in one go: the same numbers to the
        last bit and the same checks, with the pieces' unchanged arrays (density, rest strain, the
        configured rest curvature repeated) made once per ``breaks`` (the estimators build such a model
        on most cycles)."""
        if self.breaks.size != 2:
            raise ParameterError("with_profile applies to a homogeneous (one-piece) model")
        fx, fy, ft = float(bending[0]), float(bending[1]), float(torsion)
        if not (0.0 < fx < math.inf and 0.0 < fy < math.inf and 0.0 < ft < math.inf):  # NaN fails the test too
            for name, val in (("bending_x", fx), ("bending_y", fy), ("torsion", ft)):
                check_positive(f"stiffness factor {name}", val)
        cache: dict[tuple[float, ...], tuple[Any, ...]] = self.__dict__.setdefault("_profiles", {})
        # a list of floats is its own key (values already validated when they are in the cache); anything
        # else (arrays, nested lists, other numbers) goes through the checks first
        plain_list = type(breaks) is list and all(type(x) is float for x in breaks)
        pieces = cache.get(tuple(breaks)) if plain_list else None
        if pieces is None:
            b = check_finite("profile breaks", breaks)
            if b.ndim != 1:
                self._check_profile_breaks(b)  # raises, naming the breaks
            key = tuple(b.tolist())
            pieces = cache.get(key)
            if pieces is None:
                self._check_profile_breaks(b)
                p = b.size - 1
                if len(cache) >= 8:
                    cache.clear()
                rows = (b, np.repeat(self.linear_density, p), np.repeat(self.rest_strain, p, axis=0),
                        np.repeat(self.rest_curvature, p, axis=0))
                # the layout a model on these breaks has (RodModel.layout), and whether the compiled path applies
                layout = _layout(float(self.length), int(self.n_segments), np.asarray(b, dtype=float).tobytes())
                plain = all(_plain(a) for a in (*rows, self.bending_stiffness, self.shear_stiffness, self.gravity, self.distributed_moment))
                pieces = cache[key] = (*rows, layout, plain)
        b, density, strain, curvature, layout, plain = pieces
        trusted = ("breaks", "linear_density", "rest_strain", "rest_curvature", "bending_stiffness", "shear_stiffness")
        fac = np.asarray(factors, dtype=float) if plain else None
        if rest_curvature is None and fac is not None and fac.ndim == 1 and fac.size == b.size - 1:
            # compiled (the estimators' per-cycle case): the same products, checks and grid rows as below and
            # as RodModel.grid makes them, in their order, in one call
            p = fac.size
            bend, shear, packed = np.empty((p, 3)), np.empty((p, 3)), np.empty((layout.piece.shape[0], 18))
            code = _profiled_into(self.bending_stiffness, self.shear_stiffness, fx, fy, ft, fac, density, strain, curvature,
                                  self.gravity, self.distributed_moment, layout.piece, bend, shear, packed)
            if code == 0:
                new = self._derived(trusted=trusted, breaks=b, shear_stiffness=shear, bending_stiffness=bend,
                                    linear_density=density, rest_strain=strain, rest_curvature=curvature)
                new.__dict__["grid"] = RodGrid(layout=layout, packed=packed)  # what the cached property would build
                return new
            # a factor or a product refused: the checks below name it
        column = _profile_factors(factors, b.size - 1)[:, None]
        # the products scaled() and with_profile() make, in their order (shear x 1.0 is exact)
        bend = self.bending_stiffness * np.array([fx, fy, ft]) * column
        shear = self.shear_stiffness * column
        for name, value in (("bending_stiffness", bend), ("shear_stiffness", shear)):
            if not _all_finite(value):
                raise ParameterError(f"{name} must be finite, got {value!r}")
        if rest_curvature is None:
            return self._derived(trusted=trusted, breaks=b, shear_stiffness=shear, bending_stiffness=bend,
                                 linear_density=density, rest_strain=strain, rest_curvature=curvature)
        uc = check_finite("rest_curvature", np.broadcast_to(curvature + rest_curvature, curvature.shape).copy())
        return self._derived(trusted=trusted, breaks=b, shear_stiffness=shear, bending_stiffness=bend,
                             linear_density=density, rest_strain=strain, rest_curvature=uc)

    def _check_profile_breaks(self, b: np.ndarray) -> None:
        """Refuse profile breaks ``b`` (finite) that do not increase strictly from 0 to L (on Python floats:
        these arrays hold a handful of numbers, and numpy's per-call cost dominates)."""
        bl = b.tolist() if b.ndim == 1 else None
        L = self.length
        if bl is None or len(bl) < 2 or bl[0] != 0.0 or any(bl[i + 1] <= bl[i] for i in range(len(bl) - 1)) or abs(bl[-1] - L) > 1e-12 * L:
            raise ParameterError(f"profile breaks must increase strictly from 0 to length={L}, got {b}")

    def _derived(self, *, trusted: tuple[str, ...] = (), **changes: np.ndarray) -> RodModel:
        """A copy with ``changes`` that the caller has already validated, built without ``__post_init__``
        (an estimator derives a few models per cycle; their numbers are those ``replace`` would give).
        Raises ParameterError if a changed array not named in ``trusted`` (known finite: checked by the
        caller, or entries of this valid model rearranged) is not finite (a product that overflowed)."""
        untrusted = changes.keys() - trusted
        for name in _FIELD_NAMES if untrusted else ():  # in the fields' order, as the message names the first
            if name in untrusted and not _all_finite(changes[name]):
                raise ParameterError(f"{name} must be finite, got {changes[name]!r}")
        new = object.__new__(type(self))
        # the fields (a dataclass without slots keeps them in __dict__; not the cached properties), then the changes
        state = dict(zip(_FIELD_NAMES, _fields_of(self.__dict__), strict=True))
        state.update(changes)
        new.__dict__.update(state)
        return new

    def refined(self, pieces: int) -> RodModel:
        """The same rod on at least ``pieces`` pieces: the existing breaks plus ``pieces`` equal ones,
        every new piece with the properties of the old piece it lies in (so per-piece state such as a
        creeping rest curvature has room to vary along s). Shapes are unchanged."""
        n = check_count("pieces", pieces)
        b = np.unique(np.concatenate([self.breaks, np.linspace(0.0, self.length, n + 1)]))
        b = b[np.concatenate([[True], np.diff(b) > 1e-12 * self.length])]
        b[-1] = self.length
        old = np.clip(np.searchsorted(self.breaks, 0.5 * (b[:-1] + b[1:]), side="right") - 1, 0, self.breaks.size - 2)
        return replace(
            self, breaks=b, shear_stiffness=self.shear_stiffness[old].copy(), bending_stiffness=self.bending_stiffness[old].copy(),
            linear_density=self.linear_density[old].copy(), rest_strain=self.rest_strain[old].copy(),
            rest_curvature=self.rest_curvature[old].copy(),
        )

    def stretched(self, factor: float) -> RodModel:
        """The same rod ``factor`` times as long (every piece stretched alike; properties per length kept)."""
        f = float(factor)
        if not math.isfinite(f) or f <= 0:
            raise ParameterError(f"length factor must be a positive number, got {factor!r}")
        return replace(self, length=self.length * f, breaks=self.breaks * f)

    def with_options(self, **changes: object) -> RodModel:
        """A copy with fields replaced (``gravity``, ``n_segments``, ``rest_curvature``...), re-validated."""
        if "rest_curvature" in changes:
            uc = np.broadcast_to(np.asarray(changes["rest_curvature"], dtype=float), self.rest_curvature.shape)
            changes["rest_curvature"] = uc.copy()
        if "gravity" in changes:
            changes["gravity"] = np.asarray(changes["gravity"], dtype=float)
        if changes.keys() <= {"rest_curvature", "gravity"}:  # the estimator's per-cycle case: check only these
            checked = _checked_options(changes)
            return self._derived(trusted=tuple(checked), **checked)
        return replace(self, **changes)  # type: ignore[arg-type]  # fields are re-validated in __post_init__

    # ----------------------------------------------------------------- derived
    @cached_property
    def characteristic_bending(self) -> float:
        """Mean bending stiffness EI over the rod [N m^2] (sets force/moment scales EI/L^2, EI/L)."""
        p = self.breaks.size - 1
        if p < 8:  # on Python floats, the sum numpy makes of fewer than 8 terms (in order, from 0.0)
            b, L, B = self.breaks.tolist(), self.length, self.bending_stiffness.tolist()
            total = 0.0
            for i in range(p):
                total += (b[i + 1] - b[i]) / L * 0.5 * (B[i][0] + B[i][1])
            return total
        w = np.diff(self.breaks) / self.length
        return float(np.sum(w * 0.5 * (self.bending_stiffness[:, 0] + self.bending_stiffness[:, 1])))

    @property
    def weight(self) -> np.ndarray:
        """Total weight vector (3,) [N], world frame."""
        return float(np.sum(np.diff(self.breaks) * self.linear_density)) * self.gravity

    @property
    def layout(self) -> GridLayout:
        """Where the grid's steps lie (shared by every model of the same length, breaks and n_segments)."""
        return _layout(float(self.length), int(self.n_segments), np.asarray(self.breaks, dtype=float).tobytes())

    @cached_property
    def grid(self) -> RodGrid:
        """The integration grid: ``n_segments`` steps spread over the pieces, a node on every break; the
        per-step properties are the per-piece ones gathered by the layout's piece index."""
        layout = self.layout
        arrays = (self.shear_stiffness, self.bending_stiffness, self.rest_strain, self.rest_curvature,
                  self.linear_density, self.gravity, self.distributed_moment)
        if all(_plain(a) for a in arrays):
            # compiled: the same divisions and products per step, without numpy's per-call cost (an
            # estimator builds a few grids per cycle); any other input takes the numpy path below
            packed = np.empty((layout.piece.shape[0], 18))
            _pack_steps(*arrays, layout.piece, packed)
            return RodGrid(layout=layout, packed=packed)
        rows = np.empty((self.breaks.size - 1, 18))
        rows[:, 0:3] = 1.0 / self.shear_stiffness
        rows[:, 3:6] = 1.0 / self.bending_stiffness
        rows[:, 6:9] = self.rest_strain
        rows[:, 9:12] = self.rest_curvature
        rows[:, 12:15] = self.linear_density[:, None] * self.gravity[None, :]
        rows[:, 15:18] = self.distributed_moment
        return RodGrid(layout=layout, packed=rows[layout.piece])


@njit(cache=True)
def _pack_steps(shear, bending, rest_strain, rest_curvature, density, gravity, moment, piece, out):
    """``out`` (N, 18) <- RodGrid.packed: per step k of piece i = ``piece[k]``, [1 / shear[i] (3),
    1 / bending[i] (3), rest_strain[i], rest_curvature[i], density[i] x gravity (world) [N/m], moment]."""
    for k in range(piece.shape[0]):
        i = piece[k]
        for c in range(3):
            out[k, c] = 1.0 / shear[i, c]
            out[k, 3 + c] = 1.0 / bending[i, c]
            out[k, 6 + c] = rest_strain[i, c]
            out[k, 9 + c] = rest_curvature[i, c]
            out[k, 12 + c] = density[i] * gravity[c]
            out[k, 15 + c] = moment[c]


def _plain(a: np.ndarray) -> bool:
    """A float64 C-contiguous ndarray (what the compiled kernels here are compiled for)."""
    return type(a) is np.ndarray and a.dtype == np.float64 and a.flags.c_contiguous


@njit(cache=True)
def _profiled_into(bending, shear, fx, fy, ft, factors, density, rest_strain, rest_curvature, gravity, moment,
                   piece, bend_out, shear_out, packed):
    """:meth:`RodModel.profiled`'s arrays for a homogeneous model's (1, 3) ``bending``, ``shear``: per piece i,
    bend_out[i] = bending[0] x (fx, fy, ft) x factors[i], shear_out[i] = shear[0] x factors[i] (numpy's
    order); then ``packed`` (:func:`_pack_steps`). Returns 0, or 1 when a factor is not a positive finite
    number, 2 when a bending product is not finite, 3 a shear product (the caller's numpy path then names it)."""
    p = factors.shape[0]
    f = (fx, fy, ft)
    for i in range(p):
        c = factors[i]
        if not (c > 0.0 and c < math.inf):
            return 1
    for i in range(p):
        for j in range(3):
            v = bending[0, j] * f[j] * factors[i]
            if not math.isfinite(v):
                return 2
            bend_out[i, j] = v
    for i in range(p):
        for j in range(3):
            v = shear[0, j] * factors[i]
            if not math.isfinite(v):
                return 3
            shear_out[i, j] = v
    _pack_steps(shear_out, bend_out, rest_strain, rest_curvature, density, gravity, moment, piece, packed)
    return 0


_FIELD_NAMES = tuple(f.name for f in fields(RodModel))  # what RodModel._derived copies, in order
_fields_of = operator.itemgetter(*_FIELD_NAMES)  # a model's __dict__ -> its fields' values, in that order
