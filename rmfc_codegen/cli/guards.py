"""Checks a command makes before long work, and the verdict on a finished run.

- `check_size`: the cost of an arm and rule base, estimated from numbers the arm file gives
  (joints, labels) in microseconds, before the derivation or the build: an arm too large to
  derive in minutes, or a rule base too large to build, is refused with why and what to use;
- `check_offset`: the initial offset inside each joint's range;
- `run_failures`: why a finished run is no result (non-finite values, ghat <= 0, theta
  outside its box).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from rmfc_codegen.design import rules_per_joint
from rmfc_codegen.errors import UserError

# Derivation time grows about as n^3: 6 joints take 3-7 s (README, "Derivation").
DERIVE_SECONDS_6DOF = 7.0
MAX_DERIVE_SECONDS = 300.0
# The largest rule base the build handles in seconds: the n = 3 grid, 5^6 rules per joint.
MAX_RULES_PER_JOINT = 15_625
MAX_STATES = 200_000


def derive_estimate(n: int) -> float:
    """Seconds the SymPy derivation of an n-joint arm takes, about (upper end)."""
    return DERIVE_SECONDS_6DOF * (n / 6) ** 3


def check_derivable(arm: object) -> None:
    """Refuse an arm whose derivation would take more than MAX_DERIVE_SECONDS."""
    seconds = derive_estimate(arm.n)
    if seconds > MAX_DERIVE_SECONDS:
        raise UserError(f"arm: n = {arm.n} joints: the derivation grows as n^3 and would take "
                        f"about {seconds / 60:.0f} min (6 joints: {DERIVE_SECONDS_6DOF:g} s); "
                        f"at most {_max_joints()} joints are derived: split the chain or fix "
                        "joints")


def _max_joints() -> int:
    n = 1
    while derive_estimate(n + 1) <= MAX_DERIVE_SECONDS:
        n += 1
    return n


def check_size(arm: object, rule_base: str, labels: int) -> None:
    """Refuse, before any work, an arm or rule base that cannot finish (module docstring)."""
    check_derivable(arm)
    if not isinstance(labels, int) or labels < 2:
        raise UserError(f"--labels must be an integer >= 2, got {labels!r}")
    if rule_base not in ("grid", "per-joint"):
        return  # the design stage names the choices
    n = arm.n
    rules = rules_per_joint(rule_base, n, labels)
    states = 2 * n + n * (2 * rules + 1) + n
    if rules > MAX_RULES_PER_JOINT or states > MAX_STATES:
        hint = ("use --rule-base per-joint" if rule_base == "grid"
                else "use fewer labels (--labels 5, the default)")
        raise UserError(f"--rule-base {rule_base} --labels {labels}: N = {rules:,} rules per "
                        f"joint, about {states:,} closed-loop states; at most "
                        f"{MAX_RULES_PER_JOINT:,} rules per joint (the n = 3 grid of 5 labels) "
                        f"can be built and run in minutes; {hint}")


def check_offset(offset: float, ranges: Sequence[tuple[float, float]]) -> None:
    """|offset| at most the narrowest joint range (the plant starts inside its range)."""
    width = min(hi - lo for lo, hi in ranges)
    if abs(offset) > width:
        raise UserError(f"--offset {offset:g}: must be within +-{width:.4g} (the narrowest "
                        "joint range); the plant starts at q_M(0) + offset")


def run_failures(summary: Mapping) -> str:
    """Why the run gave no result ('' when it did)."""
    out = []
    if not summary.get("finite", True):
        out.append("non-finite values (the loop diverged)")
    ghat = summary.get("min_ghat")
    if ghat is not None and min(ghat) <= 0:
        out.append(f"ghat reached {min(ghat):.3g} <= 0 (eq. 15 divides by it)")
    if summary.get("theta_in_box") is False:
        out.append("the parameters left their box")
    return "; ".join(out)
