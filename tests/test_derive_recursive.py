"""The recursive form (`derive.recursive`: H by composite rigid bodies, C qd by the
Newton-Euler recursion) against the Jacobian/Christoffel form of `derive.derivation` (Lagrange
equivalence, 1e-12 relative) on seeded random planar, DH and URDF-frames arms (revolute and
prismatic) and the shipped arms; against Pinocchio's CRBA/RNEA/ABA on example-robot-data's UR5
and Panda (1e-9); the lazily derived Christoffel C; and the cache key's derivation code."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import derive
from derive import cache as derive_cache
from derive.arm import DHLink, FrameLink
from derive.derivation import derive as derive_christoffel
from derive.model import ldl_solve, model_from_derivation, to_casadi
from derive.pinocchio_model import PinocchioArm, random_states, relative_errors, robots_dir
from derive.recursive import derive_recursive
from derive.urdf import read_urdf

RTOL = 1e-12
STATES = 6


def _inertia(rng: np.random.Generator) -> tuple[tuple[float, ...], ...]:
    """A random physical inertia: R diag(a, b, c) R^T with the triangle inequalities."""
    a, b = rng.uniform(0.02, 0.1, 2)
    base = np.array([a, b, rng.uniform(abs(a - b) + 1e-3, a + b - 1e-3)])
    rot, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    m = rot @ np.diag(base) @ rot.T
    return tuple(tuple(float(x) for x in row) for row in 0.5 * (m + m.T))


def _joint(rng: np.random.Generator, i: int) -> str:
    return "prismatic" if i > 0 and rng.uniform() < 0.3 else "revolute"


def random_planar(seed: int, n: int) -> derive.Arm:
    rng = np.random.default_rng(seed)
    links = tuple(derive.PlanarLink(
        length=float(rng.uniform(0.2, 1.0)), mass=float(rng.uniform(0.5, 2.0)),
        com=(float(rng.uniform(0.1, 0.9)), float(rng.uniform(-0.1, 0.1))),
        inertia=float(rng.uniform(0.01, 0.2))) for _ in range(n))
    return derive.Arm(kind="planar", links=links, gravity=(0.0, -9.81, 0.0),
                      name=f"planar_{seed}")


def random_dh(seed: int, n: int) -> derive.Arm:
    rng = np.random.default_rng(seed)
    alphas = [0.0, np.pi / 2, -np.pi / 2, np.pi]
    links = tuple(DHLink(
        joint=_joint(rng, i), a=float(rng.uniform(-0.5, 0.5)),
        alpha=float(alphas[rng.integers(4)] if rng.uniform() < 0.6 else rng.uniform(-3, 3)),
        d=float(rng.uniform(-0.3, 0.3)), theta=float(rng.uniform(-1, 1)),
        mass=float(rng.uniform(0.5, 3.0)), com=tuple(float(x) for x in rng.uniform(-0.2, 0.2, 3)),
        inertia=_inertia(rng)) for i in range(n))
    return derive.Arm(kind="dh", links=links, gravity=(0.0, 0.0, -9.81), name=f"dh_{seed}")


def random_frames(seed: int, n: int) -> derive.Arm:
    rng = np.random.default_rng(seed)
    axes = [(0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, -1.0, 0.0)]
    links = []
    for i in range(n):
        axis = np.asarray(axes[rng.integers(4)]) if rng.uniform() < 0.6 else rng.normal(size=3)
        axis = axis / np.linalg.norm(axis)
        rpy = rng.choice([0.0, np.pi / 2, -np.pi / 2], 3) if rng.uniform() < 0.5 \
            else rng.uniform(-3, 3, 3)
        links.append(FrameLink(
            joint=_joint(rng, i), xyz=tuple(float(x) for x in rng.uniform(-0.4, 0.4, 3)),
            rpy=tuple(float(x) for x in rpy), axis=tuple(float(x) for x in axis),
            mass=float(rng.uniform(0.5, 3.0)),
            com=tuple(float(x) for x in rng.uniform(-0.2, 0.2, 3)), inertia=_inertia(rng)))
    return derive.Arm(kind="frames", links=tuple(links), gravity=(0.3, -1.0, -9.81),
                      name=f"frames_{seed}")


def _functions(model: dict) -> dict[str, ca.Function]:
    n = model["n"]
    q, qd, tau = ca.SX.sym("q", n), ca.SX.sym("qd", n), ca.SX.sym("tau", n)
    ex = to_casadi(model, q, qd)
    qdd = ldl_solve(ex["H"], tau - ex["Cqd"] - ex["g"])
    out = {k: ca.Function(k, [q, qd, tau], [ex[k]]) for k in ("H", "Cqd", "g")}
    out["forward"] = ca.Function("forward", [q, qd, tau], [qdd])
    return out


def assert_same_dynamics(arm: derive.Arm, seed: int = 0) -> dict[str, float]:
    """Recursive vs Christoffel form: worst relative error of H, C qd, g, forward."""
    new = _functions(model_from_derivation(derive_recursive(arm)))
    old = _functions(model_from_derivation(derive_christoffel(arm)))
    rng = np.random.default_rng(seed)
    worst = dict.fromkeys(new, 0.0)
    for _ in range(STATES):
        q, qd, tau = rng.uniform(-np.pi, np.pi, arm.n), *rng.uniform(-2, 2, (2, arm.n))
        # Relative to the output, or where it vanishes by symmetry (C qd of a joint moving
        # along a parallel axis, g of a horizontal arm) to its terms' size |H| |qd|^2, |H| |g|.
        size = float(np.abs(np.array(old["H"](q, qd, tau))).max())
        floor = {"Cqd": size * float(np.abs(qd).max()) ** 2,
                 "g": size * float(np.linalg.norm(arm.gravity))}
        for key in new:
            a = np.array(new[key](q, qd, tau))
            b = np.array(old[key](q, qd, tau))
            scale = max(float(np.abs(b).max()), floor.get(key, 0.0), np.finfo(float).tiny)
            worst[key] = max(worst[key], float(np.abs(a - b).max()) / scale)
    assert max(worst.values()) < RTOL, (arm.name, worst)
    return worst


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("make", [random_planar, random_dh, random_frames])
def test_recursive_equals_christoffel_form_on_random_arms(make, seed: int) -> None:
    assert_same_dynamics(make(100 + seed, 2 + seed), seed)


@pytest.mark.parametrize("name", derive.shipped_arms())
def test_recursive_equals_christoffel_form_on_shipped_arms(name: str) -> None:
    assert_same_dynamics(derive.shipped_arm(name))


def test_prismatic_and_tilted_axes_take_part() -> None:
    # The random arms above must exercise what the recursion treats specially.
    arms = [make(100 + s, 2 + s) for make in (random_dh, random_frames) for s in range(4)]
    joints = {j for arm in arms for j in arm.joint_types}
    assert joints == {"revolute", "prismatic"}


def test_lazy_christoffel_matrix_times_qd_is_the_rnea_vector(tmp_path: Path) -> None:
    arm = random_frames(7, 4)
    dyn = derive.derive_dynamics(arm, cache_dir=tmp_path)
    assert "C" not in dyn.model and "C" not in dyn.stats.casadi_instructions
    assert "_c_parts" not in dyn.__dict__  # nothing derived for C yet
    rng = np.random.default_rng(3)
    q, qd = rng.uniform(-2, 2, (2, arm.n))
    cqd = dyn.coriolis(q, qd)
    for c in (np.array(dyn.C(q, qd)), dyn.coriolis_matrix(q, qd)):
        assert np.max(np.abs(c @ qd - cqd)) <= RTOL * np.max(np.abs(cqd)) * arm.n
    assert len(list(tmp_path.glob("*.json"))) == 2  # the dynamics and the Christoffel entry
    again = derive.derive_dynamics(arm, cache_dir=tmp_path)
    assert again.stats.cache_hit
    np.testing.assert_array_equal(np.array(again.C(q, qd)), np.array(dyn.C(q, qd)))


def test_cache_key_hashes_every_derivation_module() -> None:
    # An edited recursion must re-derive: its module is part of the key's code hash.
    here = Path(derive_cache.__file__).parent
    hashed = set(derive_cache.DERIVATION_MODULES)
    for module in ("arm.py", "derivation.py", "dh.py", "model.py", "recursive.py"):
        assert module in hashed and (here / module).is_file()
    assert derive_cache.arm_key(derive.paper_arm()) != derive_cache.arm_key(
        derive.paper_arm(), "christoffel")


# ----------------------------------------------------------------------------------------
ROBOTS = robots_dir()
ROBOT_FILES = {"ur5": ("ur_description", "ur5_robot", {}),
               "panda": ("panda_description", "panda", {"tip": "panda_link8"})}


@pytest.mark.skipif(ROBOTS is None or importlib.util.find_spec("pinocchio") is None,
                    reason="pin and example-robot-data are not installed")
@pytest.mark.parametrize("robot", sorted(ROBOT_FILES))
def test_recursive_form_matches_pinocchio_crba_rnea_aba(robot: str, tmp_path: Path) -> None:
    folder, name, selection = ROBOT_FILES[robot]
    path = ROBOTS / folder / "urdf" / f"{name}.urdf"
    imp = read_urdf(path, **selection)
    reference = PinocchioArm.from_urdf(path, [j.name for j in imp.chain.joints],
                                       imp.arm.gravity, dict(imp.chain.locked))
    dyn = derive.derive_dynamics(imp.arm, cache_dir=tmp_path)
    worst = relative_errors(dyn, reference,
                            random_states(imp.arm, np.random.default_rng(5), 8))
    assert max(worst.values()) < 1e-9, worst


@pytest.mark.parametrize("name", ["paper_2link", "ur5_like"])
def test_shared_subexpressions_change_no_bit(name: str) -> None:
    """`casadi_functions` runs CasADi's cse on the translated outputs: fewer operations, and
    H, C qd, g and the forward dynamics equal the unshared expressions bit for bit."""
    from_cse = derive.derive_dynamics(derive.shipped_arm(name))
    n = from_cse.n
    q, qd, tau = ca.SX.sym("q", n), ca.SX.sym("qd", n), ca.SX.sym("tau", n)
    ex = to_casadi(from_cse.model, q, qd)
    plain = ca.Function("plain", [q, qd, tau], [ex["H"], ex["Cqd"], ex["g"],
                                                ldl_solve(ex["H"], tau - ex["Cqd"] - ex["g"])])
    rng = np.random.default_rng(7)
    for _ in range(50):
        x = [rng.uniform(-3, 3, n) for _ in range(3)]
        h, cqd, g, qdd = (np.asarray(v) for v in plain(*x))
        np.testing.assert_array_equal(np.asarray(from_cse.H(x[0])), h)
        np.testing.assert_array_equal(np.asarray(from_cse.Cqd(x[0], x[1])), cqd)
        np.testing.assert_array_equal(np.asarray(from_cse.g(x[0])), g)
        np.testing.assert_array_equal(np.asarray(from_cse.forward(*x)), qdd)
    skip = {ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST}
    ops = sum(from_cse.H.instruction_id(k) not in skip for k in range(from_cse.H.n_instructions()))
    plain_h = ca.Function("h", [q], [ex["H"]])
    assert ops <= sum(plain_h.instruction_id(k) not in skip
                      for k in range(plain_h.n_instructions()))
