"""derive: arm descriptions (TOML + dataclasses) -> Lagrangian dynamics (SymPy) -> CasADi
SX Functions and NumPy callables, cached on disk.

    arm = derive.load_arm("my_arm.toml")        # or derive.paper_arm()
    dyn = derive.derive_dynamics(arm)
    dyn.H, dyn.C, dyn.Cqd, dyn.g, dyn.forward    # casadi.Function (SX), call on SX/MX/DM
    dyn.mass_matrix(q), dyn.coriolis(q, qd), dyn.gravity(q), dyn.forward_dynamics(q, qd, tau)
"""

from .arm import (
    JOINT_TYPES,
    KINDS,
    Arm,
    ArmError,
    DHLink,
    PlanarLink,
    arm_from_mapping,
    arm_path,
    arm_to_mapping,
    check_file,
    load_arm,
    paper_arm,
    shipped_arm,
    shipped_arms,
)
from .dynamics import DeriveStats, Dynamics, derive_dynamics
from .urdf import load_any, load_urdf  # noqa: F401  (arms helper: URDF import)

__all__ = [
    "JOINT_TYPES", "KINDS", "Arm", "ArmError", "DHLink", "DeriveStats", "Dynamics",
    "PlanarLink", "arm_from_mapping", "arm_path", "arm_to_mapping", "check_file", "derive_dynamics",
    "load_arm", "paper_arm", "shipped_arm", "shipped_arms",
]
