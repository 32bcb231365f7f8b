"""The compiled simulation backends of `simulate.simulate`: "integrator" and "driver".

Both run the closed loop's generated C (`generate.generate`, compiled and cached by
`compile.load` with `compile.simulation_flags()`), and both follow `simulate`'s backend
contract: `run(closed_loop, plan, progress) -> (records, x_final, box_violation_max)`,
records = (7n x steps/output_every) columns [q; qd; qM; qdM; vartheta; tau; ghat] at the
start of each output interval.

- "integrator": CasADi's fixed-step RK4 integrator (`casadi.integrator(..., "rk", ...)`)
  over `casadi.external` of the compiled `<p>_rhs`, one step per integrator call, folded over
  an output interval and `mapaccum`-ed over a chunk of intervals, so that Python only loops
  over chunks. The step's start time and held noise enter as integrator parameters.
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


def run_driver(cl: object, plan: object, progress: bool) -> tuple[np.ndarray, np.ndarray, float]:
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
              desc="simulate (driver)") as bar:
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


def _integrator_step(cm: CompiledModel, step: float) -> ca.Function:
    """One RK4 step of CasADi's 'rk' integrator over the compiled rhs, as an MX Function
    (x0, p = [t_k; noise; theta0]) -> xf.

    Built once per library and step (its set-up costs ~n_x^3, see the module docstring), so
    the chunk Functions of every size share it."""
    key = ("step", step)
    cache = _CHUNKS.setdefault(cm, {})
    if key not in cache:
        lay = cm.model.layout
        n_x, n, n_p = lay.n_x, lay.n, lay.n_p
        rhs = ca.external(f"{cm.model.prefix}_rhs", str(cm.library))
        # The external is (x, t, noise, p) -> xdot; an integrator wants a DAE, so wrap it in
        # an MX dict with the step's start time and held noise as parameters.
        x = ca.MX.sym("x", n_x)
        tau = ca.MX.sym("t")  # time since the start of the step
        par = ca.MX.sym("par", 1 + 2 * n + n_p)  # [t_k; noise; theta0]
        ode = rhs(x, par[0] + tau, par[1 : 1 + 2 * n], par[1 + 2 * n :])
        cache[key] = ca.integrator(
            "rk4", "rk", {"x": x, "t": tau, "p": par, "ode": ode}, 0.0, step,
            {"number_of_finite_elements": 1, "simplify": True},
        )
    return cache[key]


def _integrator_chunk(
    cm: CompiledModel, n_x: int, n: int, n_p: int, step: float, every: int, samples: int
) -> ca.Function:
    """(xa, t_row, noise_cols, p) -> (xa_end, records) over `samples` output intervals of
    `every` steps; xa = [x; running max of box_violation]. Each step is one call of a
    CasADi 'rk' integrator (one RK4 finite element) over the compiled rhs."""
    p = cm.model.prefix
    lib = str(cm.library)
    outputs = ca.external(f"{p}_outputs", lib)
    box = ca.external(f"{p}_box", lib)
    step_fn = _integrator_step(cm, step)
    xa = ca.MX.sym("xa", n_x + 1)
    t = ca.MX.sym("t_k")
    nz = ca.MX.sym("noise", 2 * n)
    th0 = ca.MX.sym("theta0", n_p)
    x_next = step_fn(x0=xa[:n_x], p=ca.vertcat(t, nz, th0))["xf"]
    acc = ca.Function(
        "rk4_acc", [xa, t, nz, th0], [ca.vertcat(x_next, ca.fmax(xa[n_x], box(x_next)))]
    )
    inner = acc.fold(every) if every > 1 else acc
    t_row = ca.MX.sym("t_row", 1, every)
    nz_cols = ca.MX.sym("noise_cols", 2 * n, every)
    x0 = xa[:n_x]
    y = outputs(x0, t_row[0], nz_cols[:, 0], th0)
    # record columns [q; qd; qM; qdM; vartheta; tau; ghat] (the layout's slices)
    lay = cm.model.layout
    rec = ca.vertcat(
        *[x0[a:b] for a, b in (lay.q, lay.qd, lay.qM, lay.qdM, lay.vartheta)], y[: 2 * n]
    )
    interval = ca.Function(
        "interval", [xa, t_row, nz_cols, th0], [inner(xa, t_row, nz_cols, th0), rec]
    )
    many = interval.mapaccum("intervals", samples)
    t_all = ca.MX.sym("t_all", 1, every * samples)
    nz_all = ca.MX.sym("noise_all", 2 * n, every * samples)
    xa_all, rec_all = many(xa, t_all, nz_all, th0)
    return ca.Function(
        "chunk", [xa, t_all, nz_all, th0], [xa_all[:, -1], rec_all],
        ["xa", "t", "noise", "p"], ["xa_end", "records"],
    )


_CHUNKS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def run_integrator(
    cl: object, plan: object, progress: bool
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
    xa = np.concatenate([plan.x0, bv0[:1]])
    records = []
    done = 0
    with tqdm(total=plan.steps, unit="step", disable=not progress, delay=2.0,
              desc="simulate (integrator)") as bar:
        while done < intervals:
            count = min(per_chunk, intervals - done)
            key = (plan.step, every, count)
            if key not in cache:
                cache[key] = _integrator_chunk(cm, n_x, n, n_p, plan.step, every, count)
            k = np.arange(done * every, (done + count) * every)
            t_row = (plan.t0 + k * plan.step)[None, :]
            nz = plan.noise[k // plan.steps_per_noise].T
            xa_end, rec = cache[key](xa, t_row, nz, plan.theta0)
            xa = np.asarray(xa_end).ravel()
            records.append(np.asarray(rec))
            done += count
            bar.update(count * every)
    return np.hstack(records), xa[:-1], float(xa[-1])
