"""`derive_dynamics(arm) -> Dynamics`: derivation (or cache), CasADi and NumPy forms.

H (CRBA), C qd (RNEA) and g come from `derive.recursive`; the C matrix (Christoffel form,
`derive.derivation`, O(n^3) and most of the old derivation time) is derived, cached and
translated only when `Dynamics.C` or `Dynamics.coriolis_matrix` is first used."""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from . import cache as _cache
from .arm import Arm, ArmError
from .derivation import derive
from .model import (
    compile_python,
    count_operations,
    is_finite_model,
    ldl_solve,
    model_from_derivation,
    to_casadi,
    to_latex,
    to_python_source,
)
from .recursive import derive_recursive


@dataclass(frozen=True)
class DeriveStats:
    """What the derivation cost. ``derive_seconds`` is the SymPy time of the run that
    filled the cache (also reported on a cache hit); ``translate_seconds`` this process's
    CasADi + NumPy translation; ``operations`` counts the shared program's operations
    (H, C qd, g: the lazily derived C matrix is not part of them)."""

    derive_seconds: float
    translate_seconds: float
    operations: int
    casadi_instructions: dict[str, int]
    cache_hit: bool
    cache_path: str | None


@dataclass(frozen=True)
class Dynamics:
    """H(q) qdd + C(q, qd) qd + g(q) = tau of one arm.

    CasADi SX Functions (callable on DM, SX or MX): ``H(q)`` n x n (CRBA), ``Cqd(q, qd)``
    the vector C qd (RNEA), ``g(q)``, ``forward(q, qd, tau) = H^-1 (tau - C qd - g)`` by an
    LDL^T solve, and ``C(q, qd)`` n x n in Christoffel form, derived on first use. The NumPy
    methods evaluate generated Python source of the same model (`python_source`; the C
    matrix's source is `christoffel_source`).
    """

    n: int
    arm: Arm
    H: ca.Function
    Cqd: ca.Function
    g: ca.Function
    forward: ca.Function
    model: dict = field(repr=False, compare=False)
    python_source: str = field(repr=False, compare=False)
    stats: DeriveStats = field(compare=False)
    _numpy: dict[str, Callable] = field(repr=False, compare=False)
    _christoffel: Callable[[], dict] = field(repr=False, compare=False)

    @functools.cached_property
    def _c_parts(self) -> tuple[ca.Function, str, dict[str, Callable]]:
        model = self._christoffel()
        n = self.n
        q, qd = ca.SX.sym("q", n), ca.SX.sym("qd", n)
        c = ca.Function("C", [q, qd], [to_casadi(model, q, qd)["C"]], ["q", "qd"], ["C"])
        source = to_python_source(model, f"{self.arm.name or 'arm'} (Christoffel C)")
        return c, source, compile_python(source)

    @property
    def C(self) -> ca.Function:
        """C(q, qd), n x n, Christoffel form (Hdot - 2C skew-symmetric); derived on first use."""
        return self._c_parts[0]

    @property
    def christoffel_source(self) -> str:
        """Generated Python source of the Christoffel model (``coriolis_matrix``)."""
        return self._c_parts[1]

    def _vec(self, x: Any, what: str) -> np.ndarray:
        a = np.asarray(x, dtype=float).reshape(-1)
        if a.shape != (self.n,):
            raise ValueError(f"{what} must have {self.n} entries, got shape {np.shape(x)}")
        return a

    def mass_matrix(self, q: Any) -> np.ndarray:
        """H(q), n x n."""
        return self._numpy["mass_matrix"](self._vec(q, "q"))

    def coriolis_matrix(self, q: Any, qd: Any) -> np.ndarray:
        """C(q, qd), n x n (Christoffel form)."""
        return self._c_parts[2]["coriolis_matrix"](self._vec(q, "q"), self._vec(qd, "qd"))

    def coriolis(self, q: Any, qd: Any) -> np.ndarray:
        """The vector C(q, qd) qd."""
        return self._numpy["coriolis"](self._vec(q, "q"), self._vec(qd, "qd"))

    def gravity(self, q: Any) -> np.ndarray:
        """g(q)."""
        return self._numpy["gravity"](self._vec(q, "q"))

    def forward_dynamics(self, q: Any, qd: Any, tau: Any) -> np.ndarray:
        """qdd = H(q)^-1 (tau - C(q, qd) qd - g(q)) by a linear solve."""
        return self._numpy["forward_dynamics"](self._vec(q, "q"), self._vec(qd, "qd"),
                                               self._vec(tau, "tau"))

    def latex(self) -> str:
        return to_latex(self.model, self.arm.name or "arm")


def casadi_functions(model: dict) -> dict[str, ca.Function]:
    """H, Cqd, g and forward (LDL^T solve of H) of a derived model as SX Functions."""
    n = model["n"]
    q, qd, tau = ca.SX.sym("q", n), ca.SX.sym("qd", n), ca.SX.sym("tau", n)
    # CasADi's cse shares the subexpressions the SymPy program computes twice after the
    # translation (trig products of neighbouring joints, mostly): the same values bit for
    # bit, fewer operations (URDF UR5: H 306 -> 289, forward 911 -> 895)
    ex = {k: ca.cse(v) for k, v in to_casadi(model, q, qd).items() if k in ("H", "Cqd", "g")}
    qdd = ca.cse(ldl_solve(ex["H"], tau - ex["Cqd"] - ex["g"]))
    return {
        "H": ca.Function("H", [q], [ex["H"]], ["q"], ["H"]),
        "Cqd": ca.Function("Cqd", [q, qd], [ex["Cqd"]], ["q", "qd"], ["Cqd"]),
        "g": ca.Function("g", [q], [ex["g"]], ["q"], ["g"]),
        "forward": ca.Function("forward", [q, qd, tau], [qdd], ["q", "qd", "tau"], ["qdd"]),
    }


def _valid_model(model: Any, n: int, with_c: bool = False) -> bool:
    try:
        return (model["n"] == n and len(model["H"]) == n and len(model["Cqd"]) == n
                and len(model["g"]) == n and (not with_c or len(model["C"]) == n)
                and is_finite_model(model))
    except (KeyError, TypeError):
        return False


def _cached_model(arm: Arm, derive_fn: Callable, part: str, cache: bool,
                  directory: Path) -> tuple[dict, float, bool, Path | None]:
    """(model, derivation seconds, cache hit, entry path) of one part of the model."""
    key = _cache.arm_key(arm, part)
    entry = _cache.read(directory, key) if cache else None
    with_c = part == "christoffel"
    if entry is not None and _valid_model(entry.get("model"), arm.n, with_c):
        return (entry["model"], float(entry.get("derive_seconds", 0.0)), True,
                directory / f"{key}.json")
    derivation = derive_fn(arm)
    model = model_from_derivation(derivation)
    path = None
    if cache:
        path = _cache.write(directory, key, {"model": model,
                                             "derive_seconds": derivation.seconds})
    return model, derivation.seconds, False, path


def derive_dynamics(arm: Arm, *, cache: bool = True,
                    cache_dir: str | Path | None = None) -> Dynamics:
    """Derive (or load from the cache) the dynamics of ``arm``.

    The cache lives in ``cache_dir``, default `cache.default_cache_dir()`
    (``$RMFC_CACHE_DIR/derive`` or ``~/.cache/rmfc-codegen/derive``).
    """
    if not isinstance(arm, Arm):
        raise ArmError([f"derive_dynamics needs a derive.Arm, got {type(arm).__name__}"])
    directory = Path(cache_dir) if cache_dir is not None else _cache.default_cache_dir()
    model, derive_seconds, hit, path = _cached_model(arm, derive_recursive, "dynamics",
                                                     cache, directory)
    start = time.perf_counter()
    functions = casadi_functions(model)
    source = to_python_source(model, arm.name or "arm")
    namespace = compile_python(source)
    translate_seconds = time.perf_counter() - start
    stats = DeriveStats(
        derive_seconds=derive_seconds, translate_seconds=translate_seconds,
        operations=count_operations(model),
        casadi_instructions={k: int(f.n_instructions()) for k, f in functions.items()},
        cache_hit=hit, cache_path=str(path) if path else None)

    def christoffel() -> dict:  # the old Jacobian/Christoffel derivation, for C only
        return _cached_model(arm, derive, "christoffel", cache, directory)[0]

    return Dynamics(n=arm.n, arm=arm, model=model, python_source=source, stats=stats,
                    _numpy=namespace, _christoffel=christoffel, **functions)
