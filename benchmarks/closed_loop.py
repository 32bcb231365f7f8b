"""Closed-loop speed, side by side in one process: NumPy, CasADi VM, compiled code through
CasADi's integrator, and the compiled C driver loop.

    python3 benchmarks/closed_loop.py [--horizon 2.0] [--step S] [--seed 0]

Scenario: the paper's two-link arm and configuration, theta0 random (seed), no measurement
noise, the `rmfc paper` default step, `--horizon` seconds (default 2). Backends:
  (a) numpy       reference_numpy.simulate_numpy (plain vectorised NumPy; the baseline)
  (b) vm          simulate(backend="vm"): CasADi's virtual machine, no code generation
  (c) integrator  simulate(backend="integrator"): CasADi RK4 integrator over casadi.external
  (d) driver      simulate(backend="driver"): the generated C loop, one cffi call per chunk
Each backend runs once untimed on a short horizon first (compiling, building its CasADi
Functions), then the full horizon is timed (wall clock, best of --repeat for b-d). The
compiled backends use compile.simulation_flags() (printed). The script checks agreement
(max |q difference| <= 1e-9 among b, c, d and <= 1e-7 against a) and estimates the
arithmetic limit: scalar operations per rhs evaluation (counted on the SX expansion of the
closed loop's rhs) over the peak of one core, measured by a small generated C kernel (and,
for reference, a NumPy matmul on all cores). The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from pathlib import Path

# Run as a script, this directory comes first on sys.path, and benchmarks/derive.py would
# shadow the derive package.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

import derive  # noqa: E402
from rmfc_codegen import build, compile, initialise, simulate  # noqa: E402
from rmfc_codegen import reference_numpy as rn  # noqa: E402
from rmfc_codegen.backends import compiled_closed_loop  # noqa: E402
from rmfc_codegen.config import paper_config  # noqa: E402
from rmfc_codegen.experiments import presets  # noqa: E402
from rmfc_codegen.experiments.experiment import OUTPUT_PERIOD  # noqa: E402

AGREE_COMPILED = 1e-9  # max |q difference| among vm, integrator, driver
AGREE_NUMPY = 1e-7  # ... and against the NumPy baseline

PEAK_SOURCE = """
/* 64 independent lanes of a multiply-add: vectorises to 8 zmm / 16 ymm chains, enough to
   cover the FMA latency; 2 floating-point operations per lane and iteration. */
double peak_kernel(long long iters) {
  double acc[64], s = 0;
  long long i;
  int j;
  for (j = 0; j < 64; ++j) acc[j] = 1.0 + 1e-3 * j;
  for (i = 0; i < iters; ++i)
    for (j = 0; j < 64; ++j) acc[j] = acc[j] * 0.9999999 + 1e-7;
  for (j = 0; j < 64; ++j) s += acc[j];
  return s;
}
"""


def rhs_operations(rhs: ca.Function) -> tuple[int, dict[str, int]]:
    """Scalar operations of one rhs evaluation: the SX expansion's instructions other than
    inputs, outputs and constants (each add, mul, fmax, sqrt, ... counts one)."""
    f = rhs.expand()
    names = {getattr(ca, k): k[3:].lower() for k in dir(ca) if k.startswith("OP_")}
    counts = collections.Counter(names.get(f.instruction_id(k), "?") for k in
                                 range(f.n_instructions()))
    for k in ("input", "output", "const", "parameter"):
        counts.pop(k, None)
    return sum(counts.values()), dict(counts.most_common())


def core_peak(seconds: float = 0.3) -> float:
    """Floating-point operations per second of one core on PEAK_SOURCE (FMA allowed)."""
    flags = tuple(f for f in compile.FAST_FLAGS if f != "-ffp-contract=off") + (
        "-ffp-contract=fast",
    )
    lib = compile.compile_library(
        PEAK_SOURCE, "double peak_kernel(long long iters);", name="rmfc_peak", flags=flags
    ).lib
    iters = 1 << 16
    while True:
        t0 = time.process_time()
        lib.peak_kernel(iters)
        dt = time.process_time() - t0
        if dt > seconds / 3:
            break
        iters *= 4
    best = min(_cpu_time(lambda: lib.peak_kernel(iters)) for _ in range(3))
    return 2 * 64 * iters / best


def matmul_peak(n: int = 768) -> float:
    """Floating-point operations per second of a NumPy matmul (all cores NumPy uses)."""
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((n, n)), rng.standard_normal((n, n))
    a @ b
    best = min(_wall(lambda: a @ b) for _ in range(5))
    return 2 * n**3 / best


def _wall(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _cpu_time(fn) -> float:
    t0 = time.process_time()
    fn()
    return time.process_time() - t0


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizon", type=float, default=2.0, help="seconds simulated (>= 2)")
    parser.add_argument("--step", type=float, default=None, help="RK4 step (default: rmfc paper's)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random theta0")
    parser.add_argument("--repeat", type=int, default=2, help="timed runs of b-d (best is kept)")
    args = parser.parse_args(argv)

    config = paper_config()
    step = presets.DEFAULT_STEP if args.step is None else args.step
    every = max(1, round(OUTPUT_PERIOD / step))
    plant = derive.derive_dynamics(derive.paper_arm())
    theta0 = initialise.random_theta0(config, args.seed)
    cl = build.build_closed_loop(config, plant)
    x0 = build.initial_state(cl, theta0)
    ncl = rn.make_closed_loop(config, plant, theta0)
    steps = round(args.horizon / step)
    print(f"scenario: paper arm, random theta0 (seed {args.seed}), no noise, step {step} s, "
          f"horizon {args.horizon} s ({steps} RK4 steps, 4 rhs evaluations each), "
          f"n_x = {cl.n_x}")
    print(f"compiled flags: {' '.join(compile.simulation_flags())}")

    t0 = time.perf_counter()
    cm = compiled_closed_loop(cl)
    print(f"generate + compile (or cache hit): {time.perf_counter() - t0:.2f} s "
          f"-> {cm.library}")

    runs: dict[str, tuple[float, object]] = {}
    cpus: dict[str, float] = {}
    warm = min(args.horizon, 0.5)

    def run_numpy(horizon: float):
        return rn.simulate_numpy(ncl, ncl.initial_state(theta0), horizon, step,
                                 output_every=every)

    def run_backend(name: str):
        return lambda horizon: simulate.simulate(
            cl, x0, horizon, step, backend=name, output_every=every, progress=False
        )

    for name, fn, repeat in (
        ("numpy", run_numpy, 1),
        ("vm", run_backend("vm"), args.repeat),
        ("integrator", run_backend("integrator"), args.repeat),
        ("driver", run_backend("driver"), args.repeat),
    ):
        fn(warm if name != "numpy" else 10 * step)
        best, cpu, traj = None, None, None
        for _ in range(repeat):
            t0, c0 = time.perf_counter(), time.process_time()
            traj = fn(args.horizon)
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            if best is None or dt < best:
                best, cpu = dt, dc
        runs[name] = (best, traj)
        cpus[name] = cpu
        print(f"  ran {name:10s} {best:8.3f} s wall, {cpu:8.3f} s CPU", flush=True)

    q = {k: np.asarray(v[1].q) for k, v in runs.items()}
    diffs = {
        f"{a}-{b}": float(np.max(np.abs(q[a] - q[b])))
        for a, b in (("vm", "integrator"), ("vm", "driver"), ("integrator", "driver"),
                     ("numpy", "vm"), ("numpy", "integrator"), ("numpy", "driver"))
    }
    max_dq = max(v for k, v in diffs.items() if not k.startswith("numpy"))
    max_dq_numpy = max(v for k, v in diffs.items() if k.startswith("numpy"))

    ops, op_counts = rhs_operations(cl.rhs)
    peak1 = core_peak()
    peak_mm = matmul_peak()
    limit_evals = peak1 / ops
    evals = 4 * steps
    base = runs["numpy"][0]

    print()
    print("| backend | wall [s] | CPU [s] | speed-up vs (a), wall (CPU) | rhs evals/s | "
          "vs limit |")
    print("|---|---|---|---|---|---|")
    for label, name in zip("abcd", ("numpy", "vm", "integrator", "driver"), strict=True):
        dt = runs[name][0]
        rate = evals / dt
        print(f"| ({label}) {name} | {dt:.3f} | {cpus[name]:.3f} | {base / dt:.1f}x "
              f"({cpus['numpy'] / cpus[name]:.1f}x) | {rate:.3g} | "
              f"{limit_evals / rate:.1f}x slower |")
    print(f"| arithmetic limit | {evals / limit_evals:.4f} | | {base * limit_evals / evals:.0f}x "
          f"| {limit_evals:.3g} | 1 |")
    print()
    print(f"scalar operations per rhs evaluation (SX expansion): {ops} "
          f"({', '.join(f'{k} {v}' for k, v in list(op_counts.items())[:8])}, ...)")
    print(f"peak: one core {peak1 / 1e9:.1f} Gflop/s (generated C kernel, FMA); NumPy matmul "
          f"{peak_mm / 1e9:.1f} Gflop/s (all cores); limit = ops / one-core peak")
    print("agreement, max |q difference|: " + ", ".join(f"{k} {v:.2e}" for k, v in diffs.items()))
    t = np.asarray(runs["driver"][1].t)
    off = np.flatnonzero(np.max(np.abs(q["numpy"] - q["driver"]), axis=1) > AGREE_NUMPY)
    agree_until = float(t[off[0]]) if off.size else float(t[-1])
    x_probe, t_probe = np.asarray(x0, dtype=float).copy(), 0.3
    x_probe[: 4 * config.n] += np.random.default_rng(1).normal(0, 0.3, 4 * config.n)
    rhs_gap = float(np.max(np.abs(
        np.asarray(cl.rhs(x_probe, t_probe, np.zeros(2 * config.n), theta0)).ravel()
        - ncl.rhs(x_probe, t_probe))))
    # Sensitivity: the driver against itself from x0 moved by one rounding error in q.
    x_eps = np.asarray(x0, dtype=float).copy()
    x_eps[0] = np.nextafter(x_eps[0], np.inf)
    tr_eps = simulate.simulate(cl, x_eps, args.horizon, step, theta0=theta0, backend="driver",
                               output_every=every, progress=False)
    self_gap = float(np.max(np.abs(np.asarray(tr_eps.q) - q["driver"])))
    print(f"numpy within {AGREE_NUMPY:g} of the driver until t = {agree_until:.4f} s; the rhs "
          f"of the two at a perturbed initial state differ by {rhs_gap:.1e} (rounding). The "
          f"driver against itself from q1(0) + 1 ulp: max |q difference| {self_gap:.1e}: "
          + ("rounding stays at rounding level (RK4 stable at this step)" if self_gap < 1e-12
             else "the loop amplifies rounding (RK4 at its stability edge in the tanh layer)"))
    ok = max_dq <= AGREE_COMPILED and max_dq_numpy <= AGREE_NUMPY
    print(f"agreement {'OK' if ok else 'FAILED'} (<= {AGREE_COMPILED:g} among b, c, d; "
          f"<= {AGREE_NUMPY:g} against a)")
    result = {
        "numpy_s": runs["numpy"][0],
        "vm_s": runs["vm"][0],
        "integrator_s": runs["integrator"][0],
        "driver_s": runs["driver"][0],
        "max_dq": max_dq,
        "max_dq_numpy": max_dq_numpy,
        "numpy_agrees_until_s": agree_until,
        "driver_vs_driver_1ulp_dq": self_gap,
        "cpu_s": cpus,
        "horizon_s": args.horizon,
        "step_s": step,
        "rhs_ops": ops,
        "core_peak_flops": peak1,
        "limit_s": evals / limit_evals,
        "agree": ok,
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    sys.exit(0 if main()["agree"] else 1)
