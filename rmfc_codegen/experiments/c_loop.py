"""The sampled-data loop in one C call: the exported step plus a fixed-step plant (issue 13).

`sampled_loop.run` calls the exported package's step and the CVODES plant from Python once
per period (about 0.9 ms a period for the 6-DOF arm, almost all of it the plant). Here the
whole loop is C in one cffi library, built from three parts and cached by content
(`rmfc_codegen.compile.load`):

- the exported package (`export.export_package`, itself cached on disk by `cached_package`:
  generating it costs seconds), used only through its public API: NAME_init, NAME_step,
  the state's sample counter k, the status codes, NAME_SATURATED where the header has it;
- the plant over one period, x(t_k + Ts) from x(t_k) with tau and t_k held, by classical
  RK4 of `substeps` steps (`plant_rk4`: the derived forward dynamics, the disturbance of
  eq. 32 `laws.disturbance`, friction and armature `perturb.plant_acceleration`, the same
  right-hand side as `sampled_loop.plant_integrator`), one expanded SX Function generated
  to C by CasADi (`plant_source`; its C cached on disk by `cached_plant_source`);
- the loop, `templates/sampled_loop.c.j2`: per period the measurement (plus the noise row
  of the sample), the step, the effort clamp, the computation delay, the plant.

`run_c_loop` returns the `SampledRun` that `sampled_loop.run` returns for the
same step and plant Function (the tests compare them to the bit). Encoder quantisation is
not in the C loop (`run_c_loop` refuses it; the caller keeps the CasADi loop for it).
"""

from __future__ import annotations

import functools
import hashlib
import json
import re
import sys
from dataclasses import asdict, dataclass
from importlib.metadata import version
from pathlib import Path

import casadi as ca
import numpy as np

from derive import arm_to_mapping
from derive import cache as derive_cache
from rmfc_codegen import build, export
from rmfc_codegen import compile as rc_compile
from rmfc_codegen.config import RMFCConfig
from rmfc_codegen.driver import TEMPLATES
from rmfc_codegen.errors import ExperimentError
from rmfc_codegen.experiments.experiment import MAX_DELAY
from rmfc_codegen.experiments.perturb import JointTerms, plant_acceleration

# RK4 steps per sample period of the plant (h = Ts / 8 = 0.125 ms at 1 kHz), chosen by
# measurement (`python benchmarks/sampled_speed.py --theta0 nominal`, README): over 20 s at
# 1 kHz the closed loop stays within 5.3e-6 rad (paper arm) and 1.7e-6 rad (ur5_like) of the
# CVODES loop, whose own error that is (against CVODES at reltol 1e-12 the RK4 loop is 6.6e-10
# rad off, with 4, 8 or 16 steps), far below the tracking errors (1e-4 rad and more); every
# RMS figure agrees to the digits README prints. 8 rather than 4 for the fast joints of
# ur5_like far from the reference: one period from random states and torques (5 N m) is
# 4.7e-5 from CVODES with 8 steps, 2.9e-3 with 4; the whole C loop then costs about 21 us a
# period for ur5_like.
PLANT_RK4_SUBSTEPS = 8
# How close the loop's sample time must be to the package's NAME_SAMPLE_TIME (relative): a
# float package prints it rounded to float (1 ms as 0.00100000005f).
SAMPLE_TIME_MATCH = 1e-6
SYMBOL = "sampled_c_loop"  # the library's own C names start with it (the package's never do)
PACKAGE_CACHE = "export"  # $RMFC_CACHE_DIR/<this>: the exported packages, by content
PLANT_CACHE = "c_loop_plant"  # $RMFC_CACHE_DIR/<this>: the RK4 plants' C, by content
# What makes an exported package's bytes besides the arm, the options and theta0: the code
# of the two packages (every module and template) and the libraries that generate it.
CODE_SUFFIXES = (".py", ".j2")
GENERATING_LIBRARIES = ("casadi", "numpy", "sympy", "jinja2")
_ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class SampledRun:
    """A sampled-data run: t (K+1), plant q, qd (K+1 x n) at the sample instants, the torque
    tau (K x n) held over each period, the status of each step (K; 0 = ok)."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    tau: np.ndarray
    status: np.ndarray
    vartheta: np.ndarray | None = None  # (K+1 x n) the controller's, where the run has it
    ghat: np.ndarray | None = None  # (K x n) eq. 15's divisor of each step
    box_violation: np.ndarray | None = None  # (K) after each step, `box_violation`



def plant_rk4(plant: object, config: RMFCConfig, sample_time: float,
              substeps: int = PLANT_RK4_SUBSTEPS, terms: JointTerms | None = None) -> ca.Function:
    """The plant over one sample period by classical RK4: f(x0 = [q; qd], p = [tau; t0]) ->
    xf, `substeps` steps of h = Ts / substeps, tau held and t0 + t fed to the disturbance
    Delta(qd, t) of eq. 32 (`build.disturbance`), qdd = `plant_acceleration` (derive's
    forward dynamics, with friction and armature `terms` where given): the right-hand side
    of `sampled_loop.plant_integrator`, integrated at a fixed step instead of by CVODES.
    One SX Function of one step (expanded: no CasADi calls inside) folded `substeps` times."""
    if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
        raise ExperimentError(f"--plant-substeps: {substeps!r} must be an integer >= 1")
    n, h = config.n, float(sample_time) / substeps
    x, t, tau = ca.SX.sym("x", 2 * n), ca.SX.sym("t"), ca.SX.sym("tau", n)

    def rate(x: ca.SX, t: ca.SX) -> ca.SX:
        q, qd = x[:n], x[n:]
        tau_d = tau + build.disturbance(qd, t, config.disturbance, n)
        return ca.vertcat(qd, plant_acceleration(plant, q, qd, tau_d, terms))

    k1 = rate(x, t)
    k2 = rate(x + 0.5 * h * k1, t + 0.5 * h)
    k3 = rate(x + 0.5 * h * k2, t + 0.5 * h)
    k4 = rate(x + h * k3, t + h)
    step = ca.Function(f"{SYMBOL}_plant_step", [x, t, tau],
                       [x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)])
    # the substeps as a fold of the one step, so that the generated C holds the step once
    # and a loop (an expanded period was 8x the C, most of a first run's compile time);
    # step k starts at t0 + k h, the same sum the expanded form took
    x0, p = ca.MX.sym("x0", 2 * n), ca.MX.sym("p", n + 1)
    starts = p[n] + ca.DM([[k * h for k in range(substeps)]])
    states = step.mapaccum("substeps", substeps)(x0, starts, ca.repmat(p[:n], 1, substeps))
    return ca.Function(f"{SYMBOL}_plant", [x0, p], [states[:, -1]], ["x0", "p"], ["xf"])


@dataclass(frozen=True)
class PlantSource:
    """A plant Function as the C loop needs it: its C (`c`, CasADi's, names moved apart),
    its name, joints and work sizes (CasADi's sz_arg, sz_res, sz_iw, sz_w)."""

    c: str
    name: str
    n: int
    sizes: tuple[int, int, int, int]


def plant_source(plant_fn: ca.Function) -> PlantSource:
    """CasADi's C of the plant Function, its `casadi_` / `CASADI_` names moved to the
    library's own (`SYMBOL`) so that they cannot meet the package kernel's."""
    n = int(plant_fn.nnz_in(0)) // 2
    if plant_fn.nnz_in(1) != n + 1 or plant_fn.nnz_out(0) != 2 * n:
        raise ExperimentError("plant: a plant Function maps (x0 [2n], p [n + 1]) -> xf [2n]")
    cg = ca.CodeGenerator(plant_fn.name(), {"casadi_int": "long long", "with_header": False})
    cg.add(plant_fn)
    text = re.sub(r"\b(casadi|CASADI)_", lambda m: f"{SYMBOL}_{m.group(1)}_", cg.dump())
    sizes = (plant_fn.sz_arg(), plant_fn.sz_res(), plant_fn.sz_iw(), plant_fn.sz_w())
    return PlantSource(text, plant_fn.name(), n, tuple(int(v) for v in sizes))


def plant_key(plant: object, config: RMFCConfig, sample_time: float, substeps: int,
              terms: JointTerms | None) -> str:
    """Content hash of what `plant_rk4`'s C depends on: the plant arm (derive's model is a
    function of it and the code), the disturbance, Ts, substeps, the joint terms, the code
    (`code_hash`) and the libraries' versions."""
    data = {"arm": arm_to_mapping(plant.arm), "disturbance": asdict(config.disturbance),
            "n": config.n, "sample_time": repr(float(sample_time)), "substeps": substeps,
            "terms": None if terms is None else asdict(terms), "code": code_hash(),
            "versions": {name: version(name) for name in GENERATING_LIBRARIES}}
    blob = json.dumps(data, sort_keys=True, separators=(",", ":"), default=repr)
    return hashlib.sha256(blob.encode()).hexdigest()


def cached_plant_source(plant: object, config: RMFCConfig, sample_time: float,
                        substeps: int = PLANT_RK4_SUBSTEPS, terms: JointTerms | None = None,
                        cache: Path | None = None) -> PlantSource:
    """`plant_source(plant_rk4(...))`, generated once per content (`plant_key`; CasADi's
    code generation of the expanded RK4 costs about 0.3 s for a 6-DOF arm) and read back
    from the cache afterwards, as `cached_package`."""
    directory = (rc_compile.cache_root().parent / PLANT_CACHE) if cache is None else Path(cache)
    key = plant_key(plant, config, sample_time, substeps, terms)
    hit = derive_cache.read(directory, key)
    if hit is not None:
        try:
            return PlantSource(str(hit["c"]), str(hit["name"]), int(hit["n"]),
                               tuple(int(v) for v in hit["sizes"]))
        except (KeyError, TypeError, ValueError):
            pass  # a damaged entry is a miss
    src = plant_source(plant_rk4(plant, config, sample_time, substeps, terms))
    derive_cache.write(directory, key, asdict(src))
    return src


@functools.cache
def code_hash() -> str:
    """SHA-256 of every module and template of `derive` and `rmfc_codegen` (an edited
    export in a development checkout must not be served a package the old code wrote)."""
    digest = hashlib.sha256()
    for folder in ("derive", "rmfc_codegen"):
        for path in sorted((_ROOT / folder).rglob("*")):
            if path.suffix in CODE_SUFFIXES and path.is_file():
                digest.update(str(path.relative_to(_ROOT)).encode() + b"\0")
                digest.update(path.read_bytes())
    return digest.hexdigest()


def package_key(arm: object, arm_name: str, options: export.ExportOptions,
                theta0: np.ndarray | None) -> str:
    """Content hash of everything an exported package's bytes depend on: the arm, its file
    name (in the command line the package prints), the options, theta0 to the bit, the code
    (`code_hash`), the generating libraries' versions and the Python version."""
    data = {
        "arm": arm_to_mapping(arm),
        "arm_name": arm_name,
        "options": asdict(options),
        "theta0": None if theta0 is None else np.asarray(theta0, dtype="<f8").tobytes().hex(),
        "code": code_hash(),
        "versions": {name: version(name) for name in GENERATING_LIBRARIES},
        "python": sys.version,
    }
    blob = json.dumps(data, sort_keys=True, separators=(",", ":"), default=repr)
    return hashlib.sha256(blob.encode()).hexdigest()


def package_cache_dir() -> Path:
    """$RMFC_CACHE_DIR/export, else ~/.cache/rmfc-codegen/export (beside the build cache)."""
    return rc_compile.cache_root().parent / PACKAGE_CACHE


def cached_package(arm: object, arm_name: str, options: export.ExportOptions,
                   theta0: np.ndarray | None = None, cache: Path | None = None) -> dict[str, str]:
    """`export.export_package(arm, arm_name, options, theta0)`, generated once per content
    (`package_key`) and read back from the cache afterwards: one checksummed JSON file per
    entry, written atomically (`derive.cache.write`; a damaged entry is a miss)."""
    directory = package_cache_dir() if cache is None else Path(cache)
    key = package_key(arm, arm_name, options, theta0)
    hit = derive_cache.read(directory, key)
    if hit is not None and isinstance(hit.get("files"), dict):
        return {str(k): str(v) for k, v in hit["files"].items()}
    files = export.export_package(arm, arm_name, options, theta0)
    derive_cache.write(directory, key, {"files": files})
    return files


@dataclass(frozen=True)
class CLoop:
    """A compiled sampled loop: the cffi `library` (`compile.CompiledModel`) of one
    exported package (C prefix `prefix`, n joints, its sample time) and one plant."""

    library: object
    prefix: str
    n: int
    sample_time: float


def loop_source(files: dict[str, str], prefix: str, plant: PlantSource) -> export.HostSource:
    """The library as one translation unit: the package (`export.host_source`), the plant's
    C (`plant_source`) and the loop (`templates/sampled_loop.c.j2`), and its cdef."""
    if prefix.startswith(SYMBOL):
        raise ExperimentError(f"--prefix: {prefix!r} may not start with {SYMBOL!r} (the C "
                              "loop's own names)")
    host = export.host_source(files, prefix)
    sz_arg, sz_res, sz_iw, sz_w = (max(1, v) for v in plant.sizes)
    loop = TEMPLATES.get_template("sampled_loop.c.j2").render(
        P=prefix, UP=prefix.upper(), n=plant.n, plant_fn=plant.name, sz_arg=sz_arg,
        sz_res=sz_res, sz_iw=sz_iw, sz_w=sz_w)
    cdef = host.cdef + (
        f"int {SYMBOL}_saturated_flag(void);\n"
        f"long {SYMBOL}_box_count(void);\n"
        f"int {SYMBOL}_run({prefix}_state *state, long periods, double sample_time,\n"
        "    const double *x0, const double *noise, const double *effort, long delay,\n"
        "    double *fifo, double *xs, double *taus, int *status,\n"
        "    const double *box_lo, const double *box_hi, long box_count, double *box_max,\n"
        "    double *varthetas);\n")
    source = host.source + "\n" + plant.c + "\n" + loop
    return export.HostSource(SYMBOL, source, cdef, "long long")


def c_loop_library(files: dict[str, str], prefix: str, plant: ca.Function | PlantSource,
                   cache: Path | None = None) -> CLoop:
    """Build (or find in the compile cache, keyed by the source's hash) and load the loop
    of package `files` (C prefix `prefix`) and the plant (`plant_rk4`'s Function, or its
    `PlantSource`)."""
    header = files[f"{prefix}.h"]
    src = plant if isinstance(plant, PlantSource) else plant_source(plant)
    compiled = rc_compile.load(loop_source(files, prefix, src),
                               flags=rc_compile.simulation_flags(), cache=cache)
    n_package = int(getattr(compiled.lib, f"{prefix.upper()}_N"))
    if n_package != src.n:
        raise ExperimentError(f"plant: {src.n} joints, the exported package {n_package}")
    return CLoop(compiled, prefix, src.n, _sample_time(header, prefix))


def _sample_time(header: str, prefix: str) -> float:
    """NAME_SAMPLE_TIME of the package header (a C literal, `f` suffix allowed)."""
    macro = f"{prefix.upper()}_SAMPLE_TIME"
    for line in header.splitlines():
        parts = line.split()
        if len(parts) >= 3 and parts[:2] == ["#define", macro]:
            return float(parts[2].rstrip("fF"))
    raise ExperimentError(f"the package header defines no {macro}")


def exported_c_loop(model_arm: object, options: export.ExportOptions, theta0: np.ndarray,
                    plant: object, config: RMFCConfig, substeps: int = PLANT_RK4_SUBSTEPS,
                    terms: JointTerms | None = None) -> CLoop:
    """The loop `rmfc sampled --controller exported` runs: the package of `model_arm` (its
    file name `<name>.toml`, as `sampled_loop.run_sampled` exports it; `cached_package`)
    and `plant_rk4` of `plant` (a derive.Dynamics) at the package's sample time, both
    from their caches (`cached_plant_source`)."""
    files = cached_package(model_arm, f"{model_arm.name}.toml", options, theta0)
    src = cached_plant_source(plant, config, float(options.sample_time), substeps, terms)
    return c_loop_library(files, options.prefix, src)


def run_c_loop(loop: CLoop, x0: np.ndarray, periods: int, sample_time: float,
               noise: np.ndarray | None = None, *, effort: np.ndarray | None = None,
               delay: int = 0, quantisation: int | None = None,
               keep_saturated: bool = False,
               box: tuple[np.ndarray, np.ndarray] | None = None) -> SampledRun:
    """`sampled_loop.run(plant_fn, step, x0, periods, sample_time, noise)` with the step
    the package's (NAME_init with its defaults, then NAME_step per period at k = 0, 1, ...)
    and plant_fn the loop's plant, in one C call. `noise` (>= periods x 2n) is added to the
    measurement, row k over period k; tau is clamped to [-effort, effort] (where given)
    and applied `delay` samples late (0 before); `tau` records the applied torque. Status:
    the step's code, the NAME_SATURATED flag taken off unless `keep_saturated` (as
    `sampled_loop.export_c_step_fn`). Quantisation is refused (not in the C loop).
    `box` (lower, upper of [theta; vartheta], M_theta x M_vartheta of eqs. 25-28): the run
    also gives the largest distance of the package's theta and vartheta outside it after
    any step (`box_violation`, one entry); vartheta after every step is always given."""
    n, ts = loop.n, float(sample_time)
    if quantisation is not None:
        raise ExperimentError("--quantisation: the C loop takes exact encoders; quantised "
                              "runs go through the CasADi loop (--controller casadi)")
    if isinstance(periods, bool) or not isinstance(periods, int | np.integer) or periods < 1:
        raise ExperimentError(f"periods: {periods!r} must be an integer >= 1")
    if abs(ts - loop.sample_time) > SAMPLE_TIME_MATCH * loop.sample_time:
        raise ExperimentError(f"--sample-time: {ts!r} s, the package's is {loop.sample_time!r} s")
    if isinstance(delay, bool) or not isinstance(delay, int) or not 0 <= delay <= MAX_DELAY:
        raise ExperimentError(f"--delay: {delay!r} samples must be an integer in "
                              f"[0, {MAX_DELAY}]")
    x = np.ascontiguousarray(np.asarray(x0, dtype=float).ravel())
    if x.size != 2 * n:
        raise ExperimentError(f"x0: {x.size} entries, the plant has {2 * n}")
    nz = None
    if noise is not None:
        nz = np.ascontiguousarray(np.asarray(noise, dtype=float))
        if nz.ndim != 2 or nz.shape[0] < periods or nz.shape[1] != 2 * n:
            raise ExperimentError(f"noise: shape {nz.shape}, needs at least ({periods}, {2 * n})")
    lim = None
    if effort is not None:
        lim = np.ascontiguousarray(np.asarray(effort, dtype=float).ravel())
        if lim.size != n or not np.all(lim > 0):
            raise ExperimentError(f"--effort: {lim.tolist()} must be {n} numbers > 0")
    ffi, lib = loop.library.ffi, loop.library.lib
    state = ffi.new(f"{loop.prefix}_state *")
    code = int(getattr(lib, f"{loop.prefix}_init")(state, ffi.NULL))
    if code:
        raise ExperimentError(f"the exported package's {loop.prefix}_init returned {code}")
    xs, taus = np.empty((periods + 1, 2 * n)), np.empty((periods, n))
    status = np.empty(periods, dtype=np.intc)
    fifo = np.zeros(max(1, delay * n))

    def ptr(a: np.ndarray | None, ctype: str) -> object:
        return ffi.NULL if a is None else ffi.cast(ctype, ffi.from_buffer(a))

    n_box = int(lib.sampled_c_loop_box_count())
    lo, hi = ((np.full(n_box, -np.inf), np.full(n_box, np.inf)) if box is None else
              (np.ascontiguousarray(b, dtype=float).ravel() for b in box))
    if lo.size != n_box or hi.size != n_box:
        raise ExperimentError(f"box: {lo.size} bounds, the package's theta and vartheta "
                              f"have {n_box} entries")
    box_max, varthetas = np.zeros(1), np.empty((periods + 1, n))
    rc = lib.sampled_c_loop_run(
        state, int(periods), ts, ptr(x, "double *"), ptr(nz, "double *"), ptr(lim, "double *"),
        int(delay), ptr(fifo, "double *"), ptr(xs, "double *"), ptr(taus, "double *"),
        ptr(status, "int *"), ptr(lo, "double *"), ptr(hi, "double *"), n_box,
        ptr(box_max, "double *"), ptr(varthetas, "double *"))
    if rc:
        raise ExperimentError("the C loop's plant function failed")
    status = status.astype(int)
    if not keep_saturated:
        status &= ~int(lib.sampled_c_loop_saturated_flag())
    return SampledRun(np.arange(periods + 1) * ts, xs[:, :n], xs[:, n:], taus, status,
                      vartheta=varthetas,
                      box_violation=None if box is None else box_max.copy())
