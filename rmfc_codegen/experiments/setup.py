"""An arm's setup and its generated code: what `rmfc generate` and `rmfc simulate` start from.

`setup_arm` / `setup_for` load and derive an arm (TOML or URDF), and configure the RMFC for
it from its own model (`design.arm_config`: reference model, labels, open parameters, step):
an `ArmSetup`. `generate_arm` builds the closed loop of a setup, generates its C and compiles
it (the disk cache of `compile` is reused), and reports sizes and times.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import derive
import derive.urdf
from derive.singular import mass_matrix_problems
from rmfc_codegen import backends, build, generate
from rmfc_codegen import compile as cmp
from rmfc_codegen.config import Noise, RMFCConfig
from rmfc_codegen.design import (
    DEFAULT_LABELS,
    VARTHETA_FACTOR,
    PathFacts,
    ReferencePath,
    arm_config,
    check_rule_base,
    default_reference,
    default_step,
    joint_ranges,
    read_reference_file,
)
from rmfc_codegen.errors import ArmSetupError
from rmfc_codegen.experiments import writer


@dataclass(frozen=True)
class ArmSetup:
    """Everything a run of an arbitrary arm needs: the arm and its model, the configuration,
    the joint ranges, the reference path the defaults came from, the step and the timings."""

    name: str
    arm: Any  # derive.Arm
    dynamics: Any  # derive.Dynamics
    config: RMFCConfig
    ranges: tuple[tuple[float, float], ...]
    path: ReferencePath = field(repr=False)
    facts: PathFacts = field(repr=False)
    step: float
    derive_seconds: float


def load_arm_file(path: str | Path) -> tuple[Any, tuple[tuple[float, float] | None, ...] | None]:
    """(Arm, joint limits or None) of a .toml or .urdf arm file (derive errors pass through)."""
    path = Path(path)
    if path.suffix.lower() == ".urdf":
        imp = derive.urdf.read_urdf(path)
        return imp.arm, imp.limits
    arm = derive.load_arm(path)
    limits = tuple(getattr(link, "range", None) for link in arm.links)
    return arm, (limits if any(v is not None for v in limits) else None)


def setup_arm(arm_file: str | Path, *, rule_base: str = "per-joint",
              labels: int = DEFAULT_LABELS, reference_file: str | Path | None = None,
              noise: bool = False, disturbance: bool = True, seed: int = 0,
              step: float | None = None, vartheta_factor: float = VARTHETA_FACTOR) -> ArmSetup:
    """Load, derive and configure an arm file (the first half of `rmfc generate/simulate`)."""
    arm, limits = load_arm_file(arm_file)
    return setup_for(arm, limits, rule_base=rule_base, labels=labels,
                     reference_file=reference_file, noise=noise, disturbance=disturbance,
                     seed=seed, step=step, name=arm.name or Path(arm_file).stem,
                     vartheta_factor=vartheta_factor)


def setup_for(arm: Any, limits: Sequence[tuple[float, float] | None] | None = None, *,
              rule_base: str = "per-joint", labels: int = DEFAULT_LABELS,
              reference_file: str | Path | None = None, noise: bool = False,
              disturbance: bool = True, seed: int = 0, step: float | None = None,
              dynamics: Any = None, name: str | None = None,
              vartheta_factor: float = VARTHETA_FACTOR) -> ArmSetup:
    """`setup_arm` for a derive Arm (and its joint limits); `dynamics` skips the derivation."""
    check_rule_base(rule_base, arm.n, labels)
    start = time.perf_counter()
    dyn = derive.derive_dynamics(arm) if dynamics is None else dynamics
    derive_seconds = time.perf_counter() - start
    ranges = joint_ranges(arm.joint_types, limits)
    singular = mass_matrix_problems(arm, dyn, ranges)
    if singular:  # the design below inverts H along the path, the plant at every step
        raise ArmSetupError("; ".join(singular))
    reference = None
    source = "reference"
    if reference_file is not None:
        reference = read_reference_file(reference_file, default_reference(ranges,
                                                                          arm.joint_types))
        source = str(reference_file)
    nz = replace(Noise(), enabled=noise, seed=seed)
    config, path, facts = arm_config(dyn, ranges, rule_base=rule_base, labels=labels,
                                     reference=reference, noise=nz, disturbance=disturbance,
                                     source=source, vartheta_factor=vartheta_factor)
    chosen = default_step(config, path) if step is None else step
    return ArmSetup(name or arm.name or "arm", arm, dyn, config, ranges, path, facts, chosen,
                    derive_seconds)


def resolve_arm(spec: str) -> Path:
    """A path (.toml or .urdf), or the name of a shipped arm (``planar_3link``, ...)."""
    return derive.arm_path(spec)


# --- generate: build, generate C, compile --------------------------------------------------


@dataclass(frozen=True)
class Generated:
    """What `generate_arm` made: the closed loop, the compiled model and the report."""

    closed_loop: Any  # build.ClosedLoop
    compiled: Any  # compile.CompiledModel
    report: dict


def generate_arm(setup: ArmSetup, out: str | Path | None = None,
                 cache: str | Path | None = None) -> Generated:
    """Build the closed loop of `setup`, generate its C and compile it (the disk cache of
    `compile` is reused; `cache` points it elsewhere, e.g. a fresh directory to time gcc).
    With `out`, writes `<name>.c`, `<name>_cdef.h` and `generate.json` there."""
    t0 = time.perf_counter()
    cl = build.build_closed_loop(setup.config, setup.dynamics)
    t1 = time.perf_counter()
    model = generate.generate(cl)
    t2 = time.perf_counter()
    flags = cmp.simulation_flags()
    root = Path(cache) if cache is not None else cmp.cache_root()
    cached = (root / cmp.cache_key(model.source, model.cdef, flags)).is_dir()
    compiled = cmp.load(model, flags, cache=Path(cache) if cache is not None else None)
    t3 = time.perf_counter()
    c = setup.config
    report = {
        "arm": setup.name, "n": c.n, "joints": list(setup.arm.joint_types),
        "rule_base": c.rule_base, "labels": [lab.count for lab in c.labels],
        "rules_per_joint": cl.controller.rules, "adaptive_parameters": cl.n_p + c.n,
        "states": cl.n_x, "c_lines": model.source.count("\n"), "c_bytes": len(model.source),
        "library_bytes": Path(compiled.library).stat().st_size,
        "rhs_instructions": int(cl.rhs.n_instructions()),
        "derive_seconds": round(setup.derive_seconds, 3),
        "derive_sympy_seconds": round(setup.dynamics.stats.derive_seconds, 3),
        "derive_cache_hit": setup.dynamics.stats.cache_hit,
        "build_seconds": round(t1 - t0, 3), "generate_seconds": round(t2 - t1, 3),
        "compile_seconds": round(t3 - t2, 3), "compile_cache_hit": cached,
        "library": str(compiled.library), "step": setup.step,
    }
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        stem = c_name(setup.name)
        writer.write_text(out / f"{stem}.c", model.source)
        writer.write_text(out / f"{stem}_cdef.h", model.cdef)
        report["files"] = [str(out / f"{stem}.c"), str(out / f"{stem}_cdef.h"),
                           str(out / "generate.json")]
        writer.write_text(out / "generate.json", json.dumps(
            {"report": report, "config": repr(setup.config)}, indent=2) + "\n")
    _register_compiled(cl, compiled, flags)
    return Generated(cl, compiled, report)


def c_name(name: str) -> str:
    """`name` as a C identifier and file stem (letters, digits, _)."""
    text = "".join(ch if ch.isalnum() or ch == "_" else "_" for ch in name)
    return text if text and not text[0].isdigit() else f"arm_{text}"


def _register_compiled(closed_loop: Any, compiled: Any, flags: tuple[str, ...]) -> None:
    """Hand the compiled model to the compiled simulation backends, so that simulating this
    closed loop does not generate its C a second time (backends keep one per closed loop)."""
    per_loop = getattr(backends, "_COMPILED", None)
    if per_loop is not None:
        per_loop.setdefault(closed_loop, {})[flags] = compiled


def format_generate_report(report: Mapping[str, Any]) -> str:
    """The lines `rmfc generate` prints."""
    labels = report["labels"]
    k = labels[0] if len(set(labels)) == 1 else labels
    lines = [
        f"arm {report['arm']}: n = {report['n']} ({', '.join(report['joints'])})",
        f"rule base {report['rule_base']}, K = {k} labels per input: "
        f"N = {report['rules_per_joint']:,} rules per joint, "
        f"{report['adaptive_parameters']:,} adaptive parameters, "
        f"{report['states']:,} closed-loop states",
        f"C: {report['c_lines']:,} lines, {report['c_bytes'] / 1024:.1f} kB; library "
        f"{report['library_bytes'] / 1024:.1f} kB; rhs {report['rhs_instructions']:,} "
        "VM instructions",
        f"times: derive {report['derive_seconds']:.2f} s"
        + (" (cached)" if report["derive_cache_hit"] else "")
        + f", build {report['build_seconds']:.2f} s, generate {report['generate_seconds']:.2f} s,"
        f" compile {report['compile_seconds']:.2f} s"
        + (" (cached)" if report["compile_cache_hit"] else ""),
        f"library: {report['library']}",
    ]
    lines += [f"wrote {f}" for f in report.get("files", [])]
    return "\n".join(lines)
