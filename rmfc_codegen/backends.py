"""The compiled simulation backends of `simulate.simulate`: "integrator" and "driver".

Both run the closed loop's generated C (`generate.generate`, compiled and cached by
`compile.load` with `compile.simulation_flags()`), and both follow `simulate`'s backend
contract: `run(closed_loop, plan, progress) -> (records, x_final, box_violation_max)`,
records = (7n x steps/output_every) columns [q; qd; qM; qdM; vartheta; tau; ghat] at the
start of each output interval.

- "integrator": CasADi's fixed-step RK4 integrator (`casadi.integrator(..., "rk", ...)`)
  whose DAE is `casadi.external` of the compiled `<p>_rhs_dae` (the rhs in CasADi's DAE
  signature: no MX wrapper, so no copy of x and theta0 per stage), one step per integrator
  call, inlined into a fold over an output interval (x and the running box maximum as two
  accumulators) and `mapaccum`-ed over a chunk of intervals, so that Python only loops over
  chunks. The step's start time and held noise enter as the integrator's control u, theta0
  as its parameter p.
- "driver": the generated C loop `<p>_drive`, one cffi call per chunk, no Python per step.

Both agree with the "vm" backend bit for bit (same operations in the same order). The
integrator's set-up forms the DAE's Jacobian sparsity through the external, which it must
treat as dense: about n_x^3 work and n_x^2 memory (measured 3 s at n_x = 2512, 156 s at
9616), once per process and step. At the n = 3 grid (94 000 states) that is out of reach:
use "driver" there.

Chunks exist for the progress bar; their size does not change the result (the driver keeps
global step indices, t_k = t0 + k h, in both).
"""

from __future__ import annotations

import warnings
import weakref
from dataclasses import dataclass

import casadi as ca
import numpy as np
from tqdm import tqdm

from rmfc_codegen.compile import (
    DEFAULT_FLAGS,
    CompiledModel,
    CompileError,
    load,
    simulation_flags,
)
from rmfc_codegen.generate import GeneratedModel, generate
from rmfc_codegen.run_plan import Plan, TauAccumulator, TauRun

# Steps per cffi call of the driver (about 0.1 s at n = 2): the progress bar's resolution.
DRIVER_CHUNK_STEPS = 2000
# Steps per CasADi call of the integrator backend.
INTEGRATOR_CHUNK_STEPS = 500
# Largest state the integrator backend accepts: its set-up grows like n_x^3 (3 s at 2512
# states, 156 s at 9616); beyond this it would run for hours, so it refuses.
INTEGRATOR_MAX_STATES = 10_000

_COMPILED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def compiled_closed_loop(closed_loop: object) -> CompiledModel:
    """Generated and compiled C of `closed_loop`, once per closed loop and process (the disk
    cache makes it once per machine). If the compiler rejects the simulation flags (e.g. a
    compiler without -march=native), the build is retried with the plain default flags."""
    flags = simulation_flags()
    per_loop = _COMPILED.setdefault(closed_loop, {})
    if flags not in per_loop:
        model: GeneratedModel = generate(closed_loop)
        try:
            per_loop[flags] = load(model, flags)
        except CompileError as exc:
            if tuple(flags) == DEFAULT_FLAGS:
                raise
            warnings.warn(
                f"compiling with {' '.join(flags)} failed, retrying with "
                f"{' '.join(DEFAULT_FLAGS)}:\n{exc.stderr[-2000:]}",
                RuntimeWarning,
                stacklevel=2,
            )
            per_loop[flags] = load(model, DEFAULT_FLAGS)
    return per_loop[flags]


@dataclass
class _DriverState:
    """Work arrays of one driver run (allocated once, reused by every chunk)."""

    work: np.ndarray
    iwork: np.ndarray
    box_max: np.ndarray


def run_driver(cl: object, plan: Plan, progress: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Backend "driver": `<p>_drive` over the whole horizon, DRIVER_CHUNK_STEPS per call."""
    cm = compiled_closed_loop(cl)
    lib, prefix = cm.lib, cm.model.prefix
    drive = getattr(lib, f"{prefix}_drive")
    width = int(getattr(lib, f"{prefix}_record_width")())
    every = plan.output_every
    x = np.array(plan.x0, dtype=float)  # advanced in place by the C loop
    noise = np.ascontiguousarray(plan.noise, dtype=float)
    theta0 = np.ascontiguousarray(plan.theta0, dtype=float)
    (bv0,) = cm.call("box", x)
    st = _DriverState(
        work=np.zeros(int(getattr(lib, f"{prefix}_drive_work_size")())),
        iwork=np.zeros(int(getattr(lib, f"{prefix}_drive_iwork_size")()), dtype=cm.int_dtype),
        box_max=np.array([float(bv0[0])]),
    )
    out = np.zeros((plan.steps // every, width))
    ci = cm.model.casadi_int
    chunk = max(every, (DRIVER_CHUNK_STEPS // every) * every)
    done = 0
    with tqdm(total=plan.steps, unit="step", disable=not progress, delay=2.0,
              desc=f"{plan.label} (driver)") as bar:
        while done < plan.steps:
            count = min(chunk, plan.steps - done)
            row = done // every
            written = drive(
                cm.ptr(x), plan.t0, plan.step, done, count,
                cm.ptr(noise), noise.shape[0], plan.steps_per_noise, cm.ptr(theta0),
                every, 0, cm.ptr(out[row:]), cm.ptr(st.box_max), cm.ptr(st.work),
                cm.ptr(st.iwork, f"{ci} *"),
            )
            if written != count // every:
                raise RuntimeError(f"{prefix}_drive failed at step {done} (returned {written})")
            done += count
            bar.update(count)
    return out.T.copy(), x, float(st.box_max[0])


def run_driver_tau(cl: object, plan: Plan, every_step: bool = False,
                   progress: bool = False) -> TauRun:
    """Backend "driver" with tau's statistics (`run_plan.TauRun`): `<p>_drive` records every
    step (the same x, bit for bit: a record only reads it), each chunk reduced to one
    record per output period and tau's per-period mean, min, max and total variation
    (`run_plan.TauAccumulator`). Costs one [tau; ghat] evaluation per step."""
    cm = compiled_closed_loop(cl)
    lib, prefix = cm.lib, cm.model.prefix
    drive = getattr(lib, f"{prefix}_drive")
    width = int(getattr(lib, f"{prefix}_record_width")())
    every, n = plan.output_every, width // 7
    x = np.array(plan.x0, dtype=float)
    noise = np.ascontiguousarray(plan.noise, dtype=float)
    theta0 = np.ascontiguousarray(plan.theta0, dtype=float)
    (bv0,) = cm.call("box", x)
    box_max = np.array([float(bv0[0])])
    work = np.zeros(int(getattr(lib, f"{prefix}_drive_work_size")()))
    iwork = np.zeros(int(getattr(lib, f"{prefix}_drive_iwork_size")()), dtype=cm.int_dtype)
    chunk = max(every, (DRIVER_CHUNK_STEPS // every) * every)
    buf = np.zeros((chunk, width))
    records, acc, done = [], TauAccumulator(n, every, every_step), 0
    ci = cm.model.casadi_int
    with tqdm(total=plan.steps, unit="step", disable=not progress, delay=2.0,
              desc=f"{plan.label} (driver)") as bar:
        while done < plan.steps:
            count = min(chunk, plan.steps - done)
            written = drive(
                cm.ptr(x), plan.t0, plan.step, done, count, cm.ptr(noise), noise.shape[0],
                plan.steps_per_noise, cm.ptr(theta0), 1, 0, cm.ptr(buf), cm.ptr(box_max),
                cm.ptr(work), cm.ptr(iwork, f"{ci} *"),
            )
            if written != count:
                raise RuntimeError(f"{prefix}_drive failed at step {done} (returned {written})")
            records.append(buf[:count:every].copy())
            acc.add(buf[:count, 5 * n : 6 * n])
            done += count
            bar.update(count)
    return acc.run(np.vstack(records).T.copy(), x, float(box_max[0]))


def _integrator_step(cm: CompiledModel, step: float) -> ca.Function:
    """One RK4 step of CasADi's 'rk' integrator over the compiled `<p>_rhs_dae`, as an MX
    Function (x0, p = theta0, u = [t_k; noise]) -> xf.

    Built once per library and step (its set-up costs ~n_x^3, see the module docstring), so
    the chunk Functions of every size share it."""
    key = ("step", step)
    cache = _CHUNKS.setdefault(cm, {})
    if key not in cache:
        dae = ca.external(f"{cm.model.prefix}_rhs_dae", str(cm.library))
        cache[key] = ca.integrator(
            "rk4", "rk", dae, 0.0, step, {"number_of_finite_elements": 1, "simplify": True}
        )
    return cache[key]


def _integrator_chunk(
    cm: CompiledModel, n_x: int, n: int, n_p: int, step: float, every: int, samples: int
) -> ca.Function:
    """(x, box_max, t_row, noise_cols, p) -> (x_end, box_max_end, records) over `samples`
    output intervals of `every` steps. Each step is one call of a CasADi 'rk' integrator
    (one RK4 finite element) over the compiled rhs; x and the running max of the box
    violation are two accumulators of a fold, so neither is copied into a joint vector."""
    p = cm.model.prefix
    lib = str(cm.library)
    outputs = ca.external(f"{p}_outputs", lib)
    box = ca.external(f"{p}_box", lib)
    step_fn = _integrator_step(cm, step)
    x = ca.MX.sym("x", n_x)
    bmax = ca.MX.sym("box_max")
    t = ca.MX.sym("t_k")
    nz = ca.MX.sym("noise", 2 * n)
    th0 = ca.MX.sym("theta0", n_p)
    # inlined: a call would copy x and theta0 into the step's own work vector
    x_next = step_fn.call({"x0": x, "p": th0, "u": ca.vertcat(t, nz)}, True, False)["xf"]
    acc = ca.Function("rk4_acc", [x, bmax, t, nz, th0], [x_next, ca.fmax(bmax, box(x_next))])
    inner = acc.mapaccum("steps", every, [0, 1], [0, 1]) if every > 1 else acc
    t_row = ca.MX.sym("t_row", 1, every)
    nz_cols = ca.MX.sym("noise_cols", 2 * n, every)
    y = outputs(x, t_row[0], nz_cols[:, 0], th0)
    # record columns [q; qd; qM; qdM; vartheta; tau; ghat] (the layout's slices)
    lay = cm.model.layout
    rec = ca.vertcat(
        *[x[a:b] for a, b in (lay.q, lay.qd, lay.qM, lay.qdM, lay.vartheta)], y[: 2 * n]
    )
    xs, bs = inner(x, bmax, t_row, nz_cols, th0)
    interval = ca.Function(
        "interval", [x, bmax, t_row, nz_cols, th0], [xs[:, -1], bs[:, -1], rec]
    )
    many = interval.mapaccum("intervals", samples, [0, 1], [0, 1])
    t_all = ca.MX.sym("t_all", 1, every * samples)
    nz_all = ca.MX.sym("noise_all", 2 * n, every * samples)
    x_all, b_all, rec_all = many(x, bmax, t_all, nz_all, th0)
    return ca.Function(
        "chunk", [x, bmax, t_all, nz_all, th0], [x_all[:, -1], b_all[:, -1], rec_all],
        ["x", "box_max", "t", "noise", "p"], ["x_end", "box_max_end", "records"],
    )


_CHUNKS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def run_integrator(
    cl: object, plan: Plan, progress: bool
) -> tuple[np.ndarray, np.ndarray, float]:
    """Backend "integrator": CasADi's RK4 integrator over the compiled rhs (casadi.external)."""
    if cl.n_x > INTEGRATOR_MAX_STATES:
        raise ValueError(
            f"backend = 'integrator': the closed loop has {cl.n_x} states; CasADi's integrator "
            f"set-up grows like n_x^3 (limit here {INTEGRATOR_MAX_STATES}); use backend='driver'"
        )
    cm = compiled_closed_loop(cl)
    lay = cm.model.layout
    n, n_x, n_p = lay.n, lay.n_x, lay.n_p
    every = plan.output_every
    intervals = plan.steps // every
    per_chunk = max(1, INTEGRATOR_CHUNK_STEPS // every)
    cache = _CHUNKS.setdefault(cm, {})
    (bv0,) = cm.call("box", plan.x0)
    x, bmax = np.asarray(plan.x0, dtype=float), float(bv0[0])
    records = []
    done = 0
    with tqdm(total=plan.steps, unit="step", disable=not progress, delay=2.0,
              desc=f"{plan.label} (integrator)") as bar:
        while done < intervals:
            count = min(per_chunk, intervals - done)
            key = (plan.step, every, count)
            if key not in cache:
                cache[key] = _integrator_chunk(cm, n_x, n, n_p, plan.step, every, count)
            k = np.arange(done * every, (done + count) * every)
            t_row = (plan.t0 + k * plan.step)[None, :]
            nz = plan.noise[k // plan.steps_per_noise].T
            x_end, b_end, rec = cache[key](x, bmax, t_row, nz, plan.theta0)
            x, bmax = np.asarray(x_end).ravel(), float(b_end)
            records.append(np.asarray(rec))
            done += count
            bar.update(count * every)
    return np.hstack(records), x, bmax
