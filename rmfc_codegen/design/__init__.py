"""Design: the RMFC's numbers for an arm, computed from the design model only.

- `design.reference`: the reference model of eq. 3 from the joint ranges (`default_reference`,
  a TOML override file, the sampled `reference_path`, `check_reference`).
- `design.defaults`: labels (eq. 4), the open parameters (dead zone, box, robust term's
  start) and the integration step from the model along the reference path (spec Section 4),
  `arm_config` (the whole `RMFCConfig`), `paper_arm_config`, `random_theta0_in_box` and
  `design_numbers` (where the paper arm's open-parameter defaults come from).

Nothing here sees a plant: every number comes from the model the designer has (Remark 4).
"""

from rmfc_codegen.design.defaults import (
    BETA_MAX_FACTOR,
    DEFAULT_LABELS,
    MAX_GRID_INPUTS,
    STEP_CHOICES,
    VARTHETA_FACTOR,
    PathFacts,
    arm_config,
    check_rule_base,
    default_adaptation,
    default_disturbance,
    default_labels,
    default_step,
    design_numbers,
    firing_sums,
    paper_arm_config,
    path_facts,
    random_theta0_in_box,
    robust_size,
    rules_per_joint,
    spread_labels,
)
from rmfc_codegen.design.reference import (
    DEFAULT_PRISMATIC_RANGE,
    DEFAULT_REVOLUTE_RANGE,
    MAX_EXCURSION,
    MAX_STROKE,
    PATH_HORIZON,
    REFERENCE_FRACTION,
    ReferencePath,
    check_reference,
    default_reference,
    joint_ranges,
    read_reference_file,
    reference_overrides,
    reference_path,
    steady_gain,
)
from rmfc_codegen.errors import ArmSetupError

__all__ = [
    "ArmSetupError", "BETA_MAX_FACTOR", "DEFAULT_LABELS", "DEFAULT_PRISMATIC_RANGE",
    "DEFAULT_REVOLUTE_RANGE", "MAX_EXCURSION", "MAX_GRID_INPUTS", "MAX_STROKE", "PATH_HORIZON",
    "REFERENCE_FRACTION", "STEP_CHOICES", "VARTHETA_FACTOR", "PathFacts", "ReferencePath",
    "arm_config", "check_reference", "check_rule_base", "default_adaptation",
    "default_disturbance", "default_labels", "default_reference", "default_step",
    "design_numbers", "firing_sums", "joint_ranges", "paper_arm_config", "path_facts",
    "random_theta0_in_box", "read_reference_file", "reference_overrides", "reference_path",
    "robust_size", "rules_per_joint", "spread_labels", "steady_gain",
]
