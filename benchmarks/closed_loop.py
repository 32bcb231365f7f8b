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
timed, best of --repeat (NumPy: one run). Rates and ratios use CPU time of this
process (the machine is shared; wall is printed too). Operations executed per evaluation are
counted for the driver on what it runs (`driver_ops`: the SX expansion of
`<p>_rule_memberships` and `<p>_rhs_sums`, and its C loops by the per-entry counts in
rmfc_codegen.driver: the firing strengths, the rule sums' dots (a fused multiply-add counts
2) and phi, the rule rates of omega, the linear stages of beta, the RK4 sums and the box
check), for the Numba peer from its loop bodies (numba_loop.numba_ops), both with the
fraction of (evaluation, joint) pairs that adapt. The peak is one core's, measured by a small
generated C kernel (FMA, vectorised, its operands in registers); next to it the rate of the
rule sums' main work alone, four dot products over 625 entries in cache (FMA, one load per
multiply-add: bound by the loads, not the FMA units). The last line is one JSON object.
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
from rmfc_codegen import driver as drv  # noqa: E402
from rmfc_codegen import reference_numpy as rn  # noqa: E402
from rmfc_codegen.backends import compiled_closed_loop  # noqa: E402
from rmfc_codegen.config import paper_config  # noqa: E402
from rmfc_codegen.experiments import presets  # noqa: E402
from rmfc_codegen.experiments.experiment import OUTPUT_PERIOD  # noqa: E402

AGREE_COMPILED = 1e-9  # max |q difference| among vm, integrator, driver
AGREE_NUMPY = 1e-7  # ... and the NumPy baseline, the Numba peer
RHS_NUMBA = 1e-12  # Numba rhs against reference_numpy.rhs, relative
ORDER_PROBE = "driver, sums in 4 lanes"  # the full run's scale for another summation order

PEAK_SOURCE = """
/* Twelve independent chains of a multiply-add on vectors of W/8 doubles, held in registers
   (GCC vector extensions), enough to cover the FMA latency on both ports; 2 floating-point
   operations per lane and iteration. (An array of accumulators instead goes through memory
   on every iteration: it measured 13.5 Gflop/s where this gives 56 (W = 32) and 104 (W = 64)
   on the same core.) */
#define PEAK(W) \\
double peak_kernel##W(long long iters) { \\
  typedef double vd __attribute__((vector_size(W))); \\
  vd a[12], c, d; \\
  double s = 0; \\
  long long i; \\
  int j, k; \\
  for (j = 0; j < W / 8; ++j) { c[j] = 0.9999999; d[j] = 1e-7; } \\
  for (k = 0; k < 12; ++k) for (j = 0; j < W / 8; ++j) a[k][j] = 1.0 + 1e-3 * (k * 8 + j); \\
  for (i = 0; i < iters; ++i) { \\
    a[0] = a[0] * c + d; a[1] = a[1] * c + d; a[2] = a[2] * c + d; a[3] = a[3] * c + d; \\
    a[4] = a[4] * c + d; a[5] = a[5] * c + d; a[6] = a[6] * c + d; a[7] = a[7] * c + d; \\
    a[8] = a[8] * c + d; a[9] = a[9] * c + d; a[10] = a[10] * c + d; a[11] = a[11] * c + d; \\
  } \\
  for (k = 0; k < 12; ++k) for (j = 0; j < W / 8; ++j) s += a[k][j]; \\
  return s; \\
}
PEAK(32)
PEAK(64)

/* reps passes of four dot products of n doubles with one shared vector (the rule sums'
   beta_i . mu, omega_i . mu for two joints), 8 lanes each, with fused multiply-adds. */
double dot_passes(const double* restrict x, const double* restrict m, long long n,
    long long reps) {
  typedef double vd __attribute__((vector_size(64)));
  long long i, r, l;
  double s = 0;
  for (r = 0; r < reps; ++r) {
    vd a0 = {0}, a1 = {0}, a2 = {0}, a3 = {0}, v;
    for (i = 0; i + 8 <= n; i += 8) {
      __builtin_memcpy(&v, m + i, 64);
      vd b0, b1, b2, b3;
      __builtin_memcpy(&b0, x + i, 64); __builtin_memcpy(&b1, x + n + i, 64);
      __builtin_memcpy(&b2, x + 2 * n + i, 64); __builtin_memcpy(&b3, x + 3 * n + i, 64);
      a0 += b0 * v; a1 += b1 * v; a2 += b2 * v; a3 += b3 * v;
    }
    for (l = 0; l < 8; ++l) s += a0[l] + a1[l] + a2[l] + a3[l];
  }
  return s;
}
"""
PEAK_CDEF = """double peak_kernel32(long long iters);
double peak_kernel64(long long iters);
double dot_passes(const double* x, const double* m, long long n, long long reps);"""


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


def driver_ops(cl, ops_of: dict, adapting: float, any_adapting: float) -> tuple[float, float]:
    """(operations the driver executes per evaluation, what it executes without the
    per-joint adaptation) when a fraction `adapting` of the (evaluation, joint) pairs adapts
    and a fraction `any_adapting` of the evaluations has some joint adapting. Split driver
    (`driver.driver_source` with rule blocks): rule_memberships and rhs_sums (SX counts), R
    (the firing strengths' product over all inputs but the first), the rule sums' dots and
    phi (`driver.phi_operations`; the few rules past PHI_SPLIT not counted), the RK4 sums of
    the ungated entries; per evaluation with a joint adapting the firing strengths mu; per
    adapting joint its beta part in linear stages, its omega part's rates and RK4 sums and its
    box check (driver.*_OPS_* constants; beta is inside its box in these runs)."""
    n, rules = cl.config.n, cl.controller.rules
    nx, nt = cl.n_x, cl.n_p
    if cl.rule_blocks:
        groups = {b.mu_start: b.memberships for b in cl.rule_blocks}
        sums = rules * 2 * n * drv.SUM_OPS_PER_DOT_ENTRY
        sums += sum(drv.firing_products(m[1:]) + drv.phi_operations(m) for m in groups.values())
        still = (ops_of["rule_memberships"] + sums + ops_of["rhs_sums"]
                 + drv.RK4_OPS_PER_ENTRY_STEP * (nx - nt) / 4)
        strengths = rules * len(groups)
        per_joint = (rules * drv.LINEAR_OPS_PER_ENTRY_STEP / 4
                     + (rules + 1) * (drv.RATE_OPS_PER_ENTRY + drv.RK4_OPS_PER_ENTRY_STEP / 4)
                     + (nt / n) * drv.BOX_OPS_PER_ENTRY_STEP / 4)
        return still + any_adapting * strengths + adapting * n * per_joint, still
    still = ops_of["gates"] + ops_of["rhs_still"] + drv.RK4_OPS_PER_ENTRY_STEP * (nx - nt) / 4
    full = (ops_of["gates"] + ops_of["rhs"] + drv.RK4_OPS_PER_ENTRY_STEP * nx / 4
            + ops_of["box_violation"] / 4)
    return (1 - adapting) * still + adapting * full, still


def _peak_library():
    flags = tuple(f for f in compile.FAST_FLAGS if f != "-ffp-contract=off") + (
        "-ffp-contract=fast",
    )
    return compile.compile_library("#include <math.h>\n" + PEAK_SOURCE, PEAK_CDEF,
                                   name="rmfc_peak", flags=flags)


def _calibrated(fn, seconds: float) -> tuple[int, float]:
    """(count, best CPU time of fn(count) over 3 runs), count grown until a run takes about
    seconds / 3."""
    count = 1 << 12
    while _cpu_time(lambda c=count: fn(c)) < seconds / 3:
        count *= 4
    return count, min(_cpu_time(lambda: fn(count)) for _ in range(3))


def core_peak(seconds: float = 0.3) -> float:
    """Floating-point operations per second of one core on PEAK_SOURCE (FMA allowed), the
    better of its 32- and 64-byte vectors."""
    lib = _peak_library().lib
    rates = []
    for width, kernel in ((32, lib.peak_kernel32), (64, lib.peak_kernel64)):
        iters, best = _calibrated(kernel, seconds)
        rates.append(2 * 12 * (width // 8) * iters / best)
    return max(rates)


def dot_rate(seconds: float = 0.3, n: int = 625) -> float:
    """Floating-point operations per second of one core on four dot products of n doubles
    in cache with one shared vector (PEAK_SOURCE's dot_passes: a multiply-add counts 2)."""
    peak = _peak_library()
    rng = np.random.default_rng(0)
    x, m = rng.uniform(size=4 * n), rng.uniform(size=n)
    px, pm = (peak.ffi.cast("double*", a.ctypes.data) for a in (x, m))
    reps, best = _calibrated(lambda r: peak.lib.dot_passes(px, pm, n, r), seconds)
    return 2 * 4 * (n - n % 8) * reps / best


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
    # registered, so that Numba's on-disk cache can find the module its functions live in
    # when it loads them in a later run (else: "No module named '<dynamic>'")
    sys.modules["numba_loop"] = mod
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
    dots1 = dot_rate()
    print(f"one-core peak (generated C kernel, FMA in registers): {peak1 / 1e9:.1f} Gflop/s; "
          f"four dot products of 625 in cache (one load a multiply-add): "
          f"{dots1 / 1e9:.1f} Gflop/s", flush=True)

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
                      for k in ("rhs", "gates", "rhs_still", "box_violation", "rule_memberships",
                                "rhs_sums")}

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
            rep = 1 if name == "numpy" else args.repeat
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
            # over 20 s the adapting loop amplifies rounding: the driver against itself with
            # its rule sums in 4 lanes instead of 8 (another summation order, as Numba's is)
            # is the scale a different order is judged on. (One ulp of q1(0) is no probe:
            # rounding can absorb it, and then both runs are the same bits.)
            other = dataclasses.replace(cl)  # compiled anew
            lanes, drv.SUM_LANES = drv.SUM_LANES, 4
            try:
                compiled_closed_loop(other)
            finally:
                drv.SUM_LANES = lanes
            tr_4 = simulate.simulate(other, x0, horizon, step, backend="driver",
                                     output_every=every, progress=False)
            dq[ORDER_PROBE] = float(np.max(np.abs(np.asarray(tr_4.q) - qd_)))
        s_max = _s_max(ncl, runs["driver"][3])
        steps = round(horizon / step)
        evals = 4 * steps
        frac = active / evals  # evaluations with some joint adapting (Numba's count)
        # (evaluation, joint) pairs adapting, Numba's count (the driver's trajectory is the
        # same up to rounding)
        joint_frac = loop.joint_evaluations_adapting / (config.n * evals)
        ops, _ = driver_ops(cl, ops_of, joint_frac, frac)
        ops_nb = nl.numba_ops(cl.controller.rules, cl.controller.n_theta, cl.n_x, config.n,
                              joint_frac)
        own = {"driver": ops, "numba": ops_nb}
        print("  max |s_i| over the driver's records: "
              + ", ".join(f"{v:.3g} (d0 {d:g})" for v, d in zip(s_max, config.adaptation.d0,
                                                                 strict=True))
              + f"; evaluations with a joint adapting: {frac:.1%} (joint evaluations "
              f"{joint_frac:.1%}); operations per evaluation: driver {ops:.0f}, Numba "
              f"{ops_nb:.0f}")
        print("  max |q - q_driver|: " + ", ".join(f"{k} {v:.1e}" for k, v in dq.items()))
        base = runs["numpy"][2] / runs["numpy"][0] if "numpy" in runs else None
        numba_rate = 4 * round(runs["numba"][0] / step) / runs["numba"][2]
        driver_rate = 4 * round(runs["driver"][0] / step) / runs["driver"][2]
        rres = {"horizon_s": horizon, "ops_per_eval": ops, "numba_ops_per_eval": ops_nb,
                "adapting_fraction": frac, "adapting_joint_fraction": joint_frac,
                "max_dq_vs_driver": dq, "s_max": list(s_max)}
        for name, (h, wall, cpu, _) in runs.items():
            rate = 4 * round(h / step) / cpu
            mine = own.get(name, ops)
            row = (regime, name, h, wall, cpu, rate, mine, peak1 / (rate * mine),
                   None if base is None else base / (cpu / h), name in own)
            rows.append(row)
            rres[name] = {"simulated_s": h, "wall_s": wall, "cpu_s": cpu, "evals_per_s": rate,
                          "x_from_peak": peak1 / (rate * mine)}
        rres["driver_over_numba_cpu"] = runs["driver"][2] / runs["numba"][2]
        print(f"  per evaluation: driver {1e6 / driver_rate:.2f} us ({ops:.0f} operations at "
              f"the peak: {ops / peak1 * 1e6:.2f} us), Numba {1e6 / numba_rate:.2f} us "
              f"({ops_nb:.0f} at the peak: {ops_nb / peak1 * 1e6:.2f} us)")
        result["regimes"][regime] = rres

    print()
    print("| regime | backend | simulated (s) | wall (s) | CPU (s) | rhs evals/s (CPU) | "
          "ops executed/eval | x from one-core peak | speed-up vs NumPy |")
    print("|---|---|---|---|---|---|---|---|---|")
    for regime, name, h, wall, cpu, rate, ops, xpeak, speed, counted in rows:
        sp = "-" if speed is None else f"{speed:.0f}x"
        # driver and Numba: their own counts; NumPy, the VM and the integrator execute other
        # operations: the driver's count over their time, in parentheses, for comparison
        xp = f"{xpeak:.1f}x" if counted else f"({xpeak:.1f}x)"
        print(f"| {regime} | {name} | {h:g} | {wall:.2f} | {cpu:.2f} | {rate:.3g} | {ops:.0f} | "
              f"{xp} | {sp} |")
    print()
    print("driver CPU / Numba CPU: " + ", ".join(
        f"{k} {v['driver_over_numba_cpu']:.2f}" for k, v in result["regimes"].items())
        + " (target <= 0.5)")
    print(f"operations per evaluation (SX expansion): rhs {ops_of['rhs']}, gates "
          f"{ops_of['gates']}, rhs_still {ops_of['rhs_still']}, box_violation "
          f"{ops_of['box_violation']} (per step that moved theta), rule_memberships "
          f"{ops_of['rule_memberships']}, rhs_sums {ops_of['rhs_sums']} (the split driver's, "
          f"plus its C loops: driver.*_OPS_*); one-core peak {peak1 / 1e9:.1f} Gflop/s")
    ok = all(v["max_dq_vs_driver"].get(k, 0.0) <= AGREE_COMPILED
             for v in result["regimes"].values() for k in ("vm", "integrator"))
    ok = ok and all(v["max_dq_vs_driver"].get(k, 0.0)
                    <= max(AGREE_NUMPY, 10 * v["max_dq_vs_driver"].get(ORDER_PROBE, 0))
                    for v in result["regimes"].values() for k in ("numpy", "numba"))
    print(f"agreement {'OK' if ok else 'FAILED'} (max |q difference| against the driver "
          f"<= {AGREE_COMPILED:g} for vm, integrator; <= {AGREE_NUMPY:g} for numpy, numba, or "
          f"over the full run 10 times the driver's own change with its sums in 4 lanes; "
          f"Numba rhs <= {RHS_NUMBA:g} relative: {rhs_err:.1e})")
    result.update({"step_s": step, "core_peak_flops": peak1, "dot_flops": dots1, "ops": ops_of,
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
