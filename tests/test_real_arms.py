"""Real robot descriptions (issue 12): example-robot-data's UR and Panda arms.

- the default reference stays inside every joint's position limits with margin, a joint
  whose range keeps 0 near a limit swinging about the middle of its range
  (`design.reference.reference_centres`), checked along the sampled reference trajectory;
- moving joint zeros (`derive.arm.shift_joint_zeros`) is exact: derive at q' equals
  Pinocchio of the unshifted URDF at q' + c;
- the payload at the flange (`derive.arm.with_point_mass`) reaches the Pinocchio plant:
  the plant's URDF (what `--plant-engine pinocchio` integrates) against Pinocchio's own
  model of the original URDF with the point mass added to the last body, and against derive;
- the summary's limit use (`experiments.metrics.limit_use`) against a direct computation;
- examples/real_arms.py on UR5 over 2 s (the 20 s acceptance of both arms with
  RMFC_LONG_RUN=1).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import require

pin = require("pinocchio")

from derive import derive_dynamics  # noqa: E402
from derive.arm import shift_joint_zeros, with_point_mass  # noqa: E402
from derive.pinocchio_model import PinocchioArm, robots_dir  # noqa: E402
from derive.urdf import read_urdf  # noqa: E402
from rmfc_codegen.design.defaults import (  # noqa: E402
    COUPLING_LIMIT,
    design_centres,
    path_coupling,
)
from rmfc_codegen.design.reference import (  # noqa: E402
    LIMIT_MARGIN,
    PATH_HORIZON,
    arm_ranges,
    default_reference,
    reference_centres,
    reference_path,
    wanted_excursion,
)
from rmfc_codegen.experiments import metrics, presets, sampled_loop  # noqa: E402

ROBOTS = robots_dir()
pytestmark = pytest.mark.skipif(ROBOTS is None, reason="example-robot-data not installed")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import real_arms  # noqa: E402

SERIAL_ARMS = {  # every serial arm of example-robot-data's UR and Panda descriptions
    "ur3": ("ur_description/urdf/ur3_robot.urdf", {}),
    "ur5": ("ur_description/urdf/ur5_robot.urdf", {}),
    "ur10": ("ur_description/urdf/ur10_robot.urdf", {}),
    "ur3_limited": ("ur_description/urdf/ur3_joint_limited_robot.urdf", {}),
    "ur5_limited": ("ur_description/urdf/ur5_joint_limited_robot.urdf", {}),
    "ur10_limited": ("ur_description/urdf/ur10_joint_limited_robot.urdf", {}),
    "panda": ("panda_description/urdf/panda.urdf", {"tip": "panda_link8"}),
}


def _import(name: str):
    path, kw = SERIAL_ARMS[name]
    return read_urdf(ROBOTS / path, **kw)


def _assert_swing_inside(name: str, arm, centres) -> None:
    """Along the sampled default reference about `centres`, every joint stays within
    LIMIT_MARGIN of the distance from its centre to the nearer limit, and does swing."""
    ranges = arm_ranges(arm)
    shifted = [(lo - c, hi - c) for (lo, hi), c in zip(ranges, centres, strict=True)]
    path = reference_path(default_reference(shifted, arm.joint_types), PATH_HORIZON)
    for i, ((lo, hi), c) in enumerate(zip(ranges, centres, strict=True)):
        q = path.qM[:, i] + c  # the URDF's joint coordinate
        room = LIMIT_MARGIN * min(c - lo, hi - c)
        assert np.abs(q - c).max() <= room * (1 + 1e-9), (name, i)  # an edge centre: equal
        assert q.min() > lo and q.max() < hi
        assert np.ptp(q) > 0.5  # it does swing (rad): the margin is not met by standing still


@pytest.mark.parametrize("name", sorted(SERIAL_ARMS))
def test_default_reference_stays_inside_the_limits_with_margin(name):
    arm = _import(name).arm
    _assert_swing_inside(name, arm, reference_centres(arm_ranges(arm), arm.joint_types))


def test_panda_joint_4_and_6_swing_about_the_middle_of_their_range():
    arm = _import("panda").arm
    centres = reference_centres(arm_ranges(arm), arm.joint_types)
    lo4, hi4 = arm.links[3].range
    lo6, hi6 = arm.links[5].range
    assert centres[3] == pytest.approx(0.5 * (lo4 + hi4)) and lo4 < hi4 < 0
    assert centres[5] == pytest.approx(0.5 * (lo6 + hi6))
    assert [c for i, c in enumerate(centres) if i not in (3, 5)] == [0.0] * 5


def _correlation(g: np.ndarray) -> float:
    d = np.sqrt(np.diag(g))
    out = np.abs(g) / np.outer(d, d)
    np.fill_diagonal(out, 0.0)
    return float(out.max())


def test_panda_joint_2_swings_clear_of_the_aligned_axes():
    """At q2 = 0 Panda's axes 1 and 3 align: G = H^-1 of Pinocchio's model there couples
    the two joints almost fully; `design_centres` moves joint 2's swing to the side, within
    its margin, and the coupling along the path falls below COUPLING_LIMIT."""
    imp = _import("panda")
    arm, ranges = imp.arm, arm_ranges(imp.arm)
    oracle = _pinocchio_of("panda")
    q = np.array(reference_centres(ranges, arm.joint_types))
    assert _correlation(np.linalg.inv(oracle.mass_matrix(q))) > 0.98 > COUPLING_LIMIT
    dyn = derive_dynamics(arm)
    centres = design_centres(dyn, ranges)
    lo, hi = arm.links[1].range
    # as far from 0 as the margin allows: the swing's peak (transient included) just keeps it
    wide = [(-(b - a) / 2, (b - a) / 2) for a, b in ranges]
    peak = np.abs(reference_path(default_reference(wide, arm.joint_types)).qM[:, 1]).max()
    assert centres[1] == pytest.approx(lo + peak / LIMIT_MARGIN)
    assert peak > wanted_excursion(lo, hi, "revolute")  # the transient overshoots
    assert [c for i, c in enumerate(centres) if i != 1] == [
        c for i, c in enumerate(reference_centres(ranges, arm.joint_types)) if i != 1]
    assert path_coupling(dyn, ranges, centres) <= COUPLING_LIMIT
    _assert_swing_inside("panda", arm, centres)


def _pinocchio_of(name: str) -> PinocchioArm:
    imp = _import(name)
    return PinocchioArm.from_urdf(ROBOTS / SERIAL_ARMS[name][0],
                                  [j.name for j in imp.chain.joints],
                                  locked=dict(imp.chain.locked))


def test_shifted_joint_zeros_are_exact_against_pinocchio():
    imp = _import("panda")
    centres = np.array(reference_centres(arm_ranges(imp.arm), imp.arm.joint_types))
    shifted = derive_dynamics(shift_joint_zeros(imp.arm, tuple(centres)))
    oracle = _pinocchio_of("panda")
    rng = np.random.default_rng(3)
    for _ in range(5):
        q, qd, tau = rng.uniform(-1, 1, (3, imp.arm.n))
        h, ref_h = shifted.mass_matrix(q), oracle.mass_matrix(q + centres)
        assert np.abs(h - ref_h).max() <= 1e-9 * np.abs(ref_h).max()
        g, ref_g = shifted.gravity(q), oracle.gravity(q + centres)
        assert np.abs(g - ref_g).max() <= 1e-9 * np.abs(ref_g).max()
        qdd = shifted.forward_dynamics(q, qd, tau)
        ref = oracle.forward_dynamics(q + centres, qd, tau)
        assert np.abs(qdd - ref).max() <= 1e-9 * np.abs(ref).max()


def test_payload_at_the_flange_reaches_the_pinocchio_plant():
    imp = _import("panda")
    flange = np.asarray(imp.chain.tip_pose)[:3, 3]
    assert flange[2] == pytest.approx(0.107)  # panda_joint8: the flange 0.107 m along z7
    plant = with_point_mass(imp.arm, 1.0, flange)
    engine = PinocchioArm.from_arm(plant)  # what `--plant-engine pinocchio` integrates
    # Pinocchio's own model of the original URDF, the point mass added to the last body
    oracle = _pinocchio_of("panda")
    last = oracle.model.njoints - 1
    oracle.model.inertias[last] = oracle.model.inertias[last] + pin.Inertia(
        1.0, flange, np.zeros((3, 3)))
    oracle.data = oracle.model.createData()
    derived = derive_dynamics(plant)
    bare = _pinocchio_of("panda")
    rng = np.random.default_rng(4)
    for _ in range(5):
        q, qd, tau = rng.uniform(-1, 1, (3, plant.n))
        ref = oracle.forward_dynamics(q, qd, tau)
        for qdd in (engine.forward_dynamics(q, qd, tau), derived.forward_dynamics(q, qd, tau)):
            assert np.abs(qdd - ref).max() <= 1e-9 * np.abs(ref).max()
        ref_g = oracle.gravity(q)
        assert np.abs(engine.gravity(q) - ref_g).max() <= 1e-9 * np.abs(ref_g).max()
        # the payload is there: 1 kg at 0.107 m beyond link 7 moves g by newtons-metres
        assert np.abs(ref_g - bare.gravity(q)).max() > 0.5


def test_pinocchio_plant_engine_with_payload_agrees_with_the_derive_plant():
    """One sample period of `sampled_loop.pinocchio_plant` (what `--plant-engine pinocchio`
    steps) against `sampled_loop.plant_integrator` (CVODES on derive's model), both on UR5
    with 1 kg at tool0 and the run's disturbance: the payload reaches Pinocchio."""
    case = real_arms.arm_case("ur5")
    experiment = presets.sampled_experiment(
        case.model, horizon=1.0, controller="casadi", rule_base="per-joint",
        theta0="nominal", plant=case.plant, discretisation="implicit")
    plant = derive_dynamics(case.plant)
    engine = sampled_loop.pinocchio_plant(plant, experiment.config, 1e-3)
    cvodes = sampled_loop.plant_integrator(plant, experiment.config, 1e-3)
    bare = sampled_loop.pinocchio_plant(derive_dynamics(case.model), experiment.config, 1e-3)
    rng = np.random.default_rng(6)
    for _ in range(3):
        x0 = np.r_[rng.uniform(-1, 1, 6), rng.uniform(-1, 1, 6)]
        p = np.r_[rng.uniform(-20, 20, 6), rng.uniform(0, 5)]
        ours = np.asarray(engine(x0, p), float).ravel()
        ref = np.asarray(cvodes(x0, p), float).ravel()
        assert np.abs(ours - ref).max() <= 1e-7 * np.abs(ref).max()
        without = np.asarray(bare(x0, p), float).ravel()
        assert np.abs(without - ours).max() > 1e3 * np.abs(ours - ref).max()


class _Traj:
    def __init__(self, q, qd, tau):
        self.q, self.qd, self.tau = q, qd, tau


def test_limit_use_against_a_direct_computation():
    arm = _import("panda").arm
    rng = np.random.default_rng(5)
    q = rng.uniform(-2, 2, (50, arm.n))
    qd, tau = rng.uniform(-3, 3, (50, arm.n)), rng.uniform(-100, 100, (49, arm.n))
    use = metrics.limit_use(arm, _Traj(q, qd, tau))
    for i, link in enumerate(arm.links):
        lo, hi = link.range
        assert use["effort"][i] == pytest.approx(max(abs(v) for v in tau[:, i]) / link.effort)
        assert use["velocity"][i] == pytest.approx(max(abs(v) for v in qd[:, i]) / link.velocity)
        mid, half = (lo + hi) / 2, (hi - lo) / 2
        assert use["range"][i] == pytest.approx(max(abs(v - mid) for v in q[:, i]) / half)
        closest = min(min(v - lo, hi - v) for v in q[:, i])
        assert use["range_margin"][i] == pytest.approx(closest)
        assert use["in_range"][i] == all(lo <= v <= hi for v in q[:, i])
    assert not all(use["in_range"])  # joint 4's range excludes 0: some q in [-2, 2] leave it


def _check_run(case, result, targets: bool):
    s, traj = result.summary, result.trajectory
    assert s["finite"] and s["theta_in_box"] and s["failed_steps"] == 0
    effort = np.array([link.effort for link in case.plant.links])
    assert np.all(np.abs(traj.tau) <= effort * (1 + 1e-12))  # clamped to the URDF's efforts
    use = s["limit_use"]
    direct = np.abs(traj.tau).max(axis=0) / effort
    assert np.allclose(use["effort"], direct, rtol=1e-12)
    assert all(use["in_range"])
    assert max(s["saturation_fraction"]) <= real_arms.MAX_SATURATION
    if targets:
        assert max(s["rms"]["10-20"]) < real_arms.TARGET_RMS


def test_real_arm_ur5_two_seconds():
    case = real_arms.arm_case("ur5")
    assert case.zeros == (0.0,) * 6  # UR5's +-2 pi ranges hold the swing about 0
    result = real_arms.run_arm(case, horizon=2.0, plant_engine="derive")
    _check_run(case, result, targets=False)
    assert result.experiment.plant != result.experiment.model  # the payload is the plant's


@pytest.mark.skipif(not os.environ.get("RMFC_LONG_RUN"), reason="set RMFC_LONG_RUN=1: the "
                    "20 s acceptance of both arms (about a minute each)")
@pytest.mark.parametrize("name", sorted(real_arms.ARMS))
def test_real_arm_acceptance(name):
    case = real_arms.arm_case(name)
    _check_run(case, real_arms.run_arm(case, horizon=20.0, plant_engine="derive"), True)
