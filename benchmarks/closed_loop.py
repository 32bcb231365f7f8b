"""Closed-loop speed, side by side in one process, in three regimes: NumPy, CasADi VM,
compiled code through CasADi's integrator, the generated C driver loop, and a Numba peer.

    python3 benchmarks/closed_loop.py [--step S] [--seed 0] [--repeat 2] [--short 0.5]
                                      [--full 20] [--no-full]

Needs the benchmark extra for the Numba peer (`pip install '.[bench]'`). Scenario: the
paper's two-link arm and configuration, theta0 random (seed), no measurement noise, RK4 at
`--step` (default `presets.DEFAULT_STEP`, 1/64 ms). Regimes:
  dead zone   0-2 s of the paper scenario: both joints stay inside their dead zones on every
              evaluation (the max |s_i| against d0_i is printed), so the driver evaluates
              `<p>_gates` and `<p>_rhs_still` only and skips the theta spans;
  adapting    0-2 s with d0 = 0 (config.adaptation): both joints adapt on every evaluation,
              the driver evaluates `<p>_gates` and the full `<p>_rhs`;
  full        0-`--full` s (default 20) of the paper scenario: the mix (the joints first leave
              their dead zones near t = 3.3 s); driver and Numba only.
Backends:
  (a) numpy       reference_numpy.simulate_numpy (plain vectorised NumPy; the baseline)
  (b) vm          simulate(backend="vm"): CasADi's virtual machine, no code generation
  (c) integrator  simulate(backend="integrator"): CasADi RK4 over casadi.external (dead zone)
  (d) driver      simulate(backend="driver"): the generated C loop, one cffi call per chunk
  (e) numba       benchmarks/numba_loop.py: the same closed loop written in Numba as a
                  performance-minded user would (its rhs is checked against
                  reference_numpy.rhs to 1e-12 relative at random states first)
In the adapting regime (a) and (b) run `--short` seconds (their rate is what is compared).
Each backend runs once untimed on a short horizon first (compiling, JIT), then the horizon is
timed, best of --repeat (one run in the full regime). Rates and ratios use CPU time of this
process (the machine is shared; wall is printed too). Operations executed per evaluation are
counted on the SX expansion of the Functions the driver actually calls (gates + rhs_still
inside the dead zones, gates + rhs outside) plus the RK4 passes over the entries that move
(13 operations per entry and step) and the box check of a step that moved theta; the peak is
one core's, measured by a small generated C kernel (FMA, vectorised). The last line is one
JSON object.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import importlib.util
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
AGREE_NUMPY = 1e-7  # ... and the NumPy baseline, the Numba peer
RHS_NUMBA = 1e-12  # Numba rhs against reference_numpy.rhs, relative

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


def _numba_module():
    """benchmarks/numba_loop.py (this directory is off sys.path, see above)."""
    path = Path(__file__).with_name("numba_loop.py")
    spec = importlib.util.spec_from_file_location("numba_loop", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _adapting(config):
    """The paper configuration with d0 = 0: both joints adapt on every evaluation."""
    return dataclasses.replace(
        config, adaptation=dataclasses.replace(config.adaptation, d0=(0.0,) * config.n))


def _timed(fn, horizon: float, repeat: int):
    """(best wall, CPU of that run, result) of `repeat` runs of fn(horizon)."""
    best = None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn(horizon)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        if best is None or dc < best[1]:
            best = (dt, dc, out)
    return best


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--step", type=float, default=None, help="RK4 step (default: rmfc paper's)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random theta0")
    parser.add_argument("--repeat", type=int, default=2, help="timed runs (best is kept)")
    parser.add_argument("--short", type=float, default=0.5,
                        help="horizon of NumPy and the VM in the adapting regime (s)")
    parser.add_argument("--full", type=float, default=20.0, help="horizon of the full regime")
    parser.add_argument("--no-full", action="store_true", help="skip the full regime")
    args = parser.parse_args(argv)

    nl = _numba_module()
    step = presets.DEFAULT_STEP if args.step is None else args.step
    every = max(1, round(OUTPUT_PERIOD / step))
    plant = derive.derive_dynamics(derive.paper_arm())
    paper = paper_config()
    theta0 = initialise.random_theta0(paper, args.seed)
    print(f"paper arm, random theta0 (seed {args.seed}), no noise, RK4 step {step} s "
          f"(4 rhs evaluations per step), records every {every} steps")
    print(f"compiled flags: {' '.join(compile.simulation_flags())}")
    peak1 = core_peak()
    print(f"one-core peak (generated C kernel, FMA): {peak1 / 1e9:.1f} Gflop/s", flush=True)

    regimes = [("dead zone", paper, 2.0), ("adapting", _adapting(paper), 2.0)]
    if not args.no_full:
        regimes.append(("full", paper, args.full))
    rows, result, rhs_err, ops_of = [], {"regimes": {}}, 0.0, {}
    for regime, config, horizon in regimes:
        cl = build.build_closed_loop(config, plant)
        x0 = build.initial_state(cl, theta0)
        ncl = rn.make_closed_loop(config, plant, theta0)
        loop = nl.NumbaLoop(config, theta0)
        err = nl.check_rhs(loop, plant, theta0, trials=100, seed=args.seed)
        rhs_err = max(rhs_err, err)
        assert err <= RHS_NUMBA, f"Numba rhs differs from reference_numpy.rhs by {err:.1e}"
        t0 = time.perf_counter()
        compiled_closed_loop(cl)
        print(f"\n[{regime}] horizon {horizon} s; generate + compile (or cache hit) "
              f"{time.perf_counter() - t0:.1f} s; Numba rhs vs reference_numpy.rhs: max "
              f"relative error {err:.1e}", flush=True)
        if not ops_of:
            ops_of = {k: rhs_operations(getattr(cl, k))[0]
                      for k in ("rhs", "gates", "rhs_still", "box_violation")}

        def run_numpy(h, ncl=ncl):
            return rn.simulate_numpy(ncl, ncl.initial_state(theta0), h, step,
                                     output_every=every)

        def run_backend(name, cl=cl, x0=x0):
            return lambda span: simulate.simulate(cl, x0, span, step, backend=name,
                                                  output_every=every, progress=False)

        def run_numba(h, loop=loop):
            return loop.simulate(loop.initial_state(theta0), h, step, every)

        short = regime == "adapting"
        plan = {"dead zone": ("numpy", "vm", "integrator", "driver", "numba"),
                "adapting": ("numpy", "vm", "driver", "numba"),
                "full": ("driver", "numba")}[regime]
        fns = {"numpy": run_numpy, "numba": run_numba}
        runs = {}
        for name in plan:
            fn = fns.get(name) or run_backend(name)
            h = args.short if short and name in ("numpy", "vm") else horizon
            fn(10 * step if name == "numpy" else min(h, 0.1))
            rep = 1 if name == "numpy" or regime == "full" else args.repeat
            runs[name] = (h, *_timed(fn, h, rep))
            print(f"  {name:10s} {h:5.2f} s simulated: {runs[name][1]:7.2f} s wall, "
                  f"{runs[name][2]:7.2f} s CPU", flush=True)

        # agreement: q of each backend against the driver over the common records
        qd_ = np.asarray(runs["driver"][3].q)
        rec, _, _, active = runs["numba"][3]
        dq = {"numba": float(np.max(np.abs(rec[:, :2] - qd_)))}
        for name in ("numpy", "vm", "integrator"):
            if name in runs:
                qb = np.asarray(runs[name][3].q)
                dq[name] = float(np.max(np.abs(qb - qd_[: len(qb)])))
        if regime == "full":
            # over 20 s the adapting loop amplifies rounding: the driver against itself from
            # q1(0) + 1 ulp is the scale a different summation order is judged on
            x_eps = np.asarray(x0, dtype=float).copy()
            x_eps[0] = np.nextafter(x_eps[0], np.inf)
            tr_eps = simulate.simulate(cl, x_eps, horizon, step, theta0=theta0,
                                       backend="driver", output_every=every, progress=False)
            dq["driver q1(0) + 1 ulp"] = float(np.max(np.abs(np.asarray(tr_eps.q) - qd_)))
        s_max = _s_max(ncl, runs["driver"][3])
        steps = round(horizon / step)
        evals = 4 * steps
        frac = active / evals  # evaluations with some joint adapting (Numba's count)
        nx, nt = cl.n_x, cl.n_x - 4 * config.n - config.n
        ops_still = ops_of["gates"] + ops_of["rhs_still"] + 13 * (nx - nt) / 4
        ops_rhs = ops_of["gates"] + ops_of["rhs"] + 13 * nx / 4 + ops_of["box_violation"] / 4
        ops = (1 - frac) * ops_still + frac * ops_rhs
        print("  max |s_i| over the driver's records: "
              + ", ".join(f"{v:.3g} (d0 {d:g})" for v, d in zip(s_max, config.adaptation.d0,
                                                                 strict=True))
              + f"; evaluations with a joint adapting: {frac:.1%}; operations executed per "
              f"evaluation {ops:.0f}")
        print("  max |q - q_driver|: " + ", ".join(f"{k} {v:.1e}" for k, v in dq.items()))
        base = runs["numpy"][2] / runs["numpy"][0] if "numpy" in runs else None
        rres = {"horizon_s": horizon, "ops_per_eval": ops, "adapting_fraction": frac,
                "max_dq_vs_driver": dq, "s_max": list(s_max)}
        for name, (h, wall, cpu, _) in runs.items():
            rate = 4 * round(h / step) / cpu
            flops = rate * ops
            row = (regime, name, h, wall, cpu, rate, ops, peak1 / flops,
                   None if base is None else base / (cpu / h))
            rows.append(row)
            rres[name] = {"simulated_s": h, "wall_s": wall, "cpu_s": cpu, "evals_per_s": rate,
                          "x_from_peak": peak1 / flops}
        rres["driver_over_numba_cpu"] = runs["driver"][2] / runs["numba"][2]
        result["regimes"][regime] = rres

    print()
    print("| regime | backend | simulated (s) | wall (s) | CPU (s) | rhs evals/s (CPU) | "
          "ops executed/eval (driver's) | x from one-core peak | speed-up vs NumPy |")
    print("|---|---|---|---|---|---|---|---|---|")
    for regime, name, h, wall, cpu, rate, ops, xpeak, speed in rows:
        sp = "-" if speed is None else f"{speed:.0f}x"
        # NumPy and Numba execute other operations: the driver's count over their time,
        # for comparison only
        xp = f"({xpeak:.1f}x)" if name in ("numpy", "numba") else f"{xpeak:.1f}x"
        print(f"| {regime} | {name} | {h:g} | {wall:.2f} | {cpu:.2f} | {rate:.3g} | {ops:.0f} | "
              f"{xp} | {sp} |")
    print()
    print("driver CPU / Numba CPU: " + ", ".join(
        f"{k} {v['driver_over_numba_cpu']:.2f}" for k, v in result["regimes"].items())
        + " (target <= 0.5)")
    print(f"operations per evaluation (SX expansion): rhs {ops_of['rhs']}, gates "
          f"{ops_of['gates']}, rhs_still {ops_of['rhs_still']}, box_violation "
          f"{ops_of['box_violation']} (per step that moved theta); one-core peak "
          f"{peak1 / 1e9:.1f} Gflop/s")
    ok = all(v["max_dq_vs_driver"].get(k, 0.0) <= AGREE_COMPILED
             for v in result["regimes"].values() for k in ("vm", "integrator"))
    ok = ok and all(v["max_dq_vs_driver"].get(k, 0.0)
                    <= max(AGREE_NUMPY, 10 * v["max_dq_vs_driver"].get("driver q1(0) + 1 ulp", 0))
                    for v in result["regimes"].values() for k in ("numpy", "numba"))
    print(f"agreement {'OK' if ok else 'FAILED'} (max |q difference| against the driver "
          f"<= {AGREE_COMPILED:g} for vm, integrator; <= {AGREE_NUMPY:g} for numpy, numba, or "
          f"10 times the driver's own 1-ulp sensitivity over the full run; "
          f"Numba rhs <= {RHS_NUMBA:g} relative: {rhs_err:.1e})")
    result.update({"step_s": step, "core_peak_flops": peak1, "ops": ops_of,
                   "numba_rhs_rel_err": rhs_err, "agree": ok})
    print(json.dumps(result))
    return result


def _s_max(ncl, traj) -> np.ndarray:
    """max over the records of |s_i| = |b^T P_i e_i| (no noise)."""
    e_q = np.asarray(traj.q) - np.asarray(traj.qM)
    e_qd = np.asarray(traj.qd) - np.asarray(traj.qdM)
    return np.max(np.abs(ncl.pb[:, 0] * e_q + ncl.pb[:, 1] * e_qd), axis=0)


if __name__ == "__main__":
    sys.exit(0 if main()["agree"] else 1)
