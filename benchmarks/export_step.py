"""Benchmark of the exported controller step (issue 4, part 5).

    python3 benchmarks/export_step.py [--steps 20000] [--repeats 5] [--rule-base grid]

Per-step CPU time of `NAME_step` of the exported package, double and float, on this
machine, beside the same step (`discrete.discrete_step`, implicit) in CasADi's virtual machine, as a
ratio. Each is the best of `--repeats` runs over `--steps` steps:
- C native: a small C loop around NAME_step, built with gcc -O2 (the package Makefile's
  default) and with -O3 -march=native, timed with clock_gettime(CLOCK_PROCESS_CPUTIME_ID);
- C via cffi: NAME_step called from a Python loop (what export.HostController pays);
- CasADi VM: the step folded over the steps with `mapaccum` in one call, so that neither
  Python nor the numpy -> DM conversion of the 2.5k-entry state is counted.
Target: n = 2 full grid, under 20 us per step in double (C native). Also printed: the
work array of the exported C against CasADi's VM figure for sampled_step, sizeof the
controller state on a 32-bit target, and (where arm-none-eabi-gcc is installed) the
Cortex-M4 object's text / data / bss from arm-none-eabi-size.

Issue 18 (items 5, 6), the figures a package states (`export.resources`) beside their
measurement:
- near / far: the C -O2 step at states near the rules (the sequence above) and far from
  every rule centre (xbar = (2.9, -2.9, 2.9, -2.9), fixed), with the FPU's default mode
  and with flush-to-zero and denormals-are-zero set (MXCSR): equal times = no subnormals;
- Cortex-M4 instructions per step: NAME.c, the loop and newlib's libm built with
  arm-none-eabi-gcc for the Cortex-M4 (a bare `_start` making the Linux exit call), run
  under `qemu-arm -singlestep -d exec,nochain`, one trace line per executed instruction,
  (3 steps - 1 step) / 2. Cycles are about instructions x CPI, CPI 1 to 1.5 on a
  Cortex-M4 (1-cycle ALU and FPU operations, 2-cycle loads, 14-cycle vdiv / vsqrt, branch
  refills and flash wait states), beside the export-time estimate from the operation count;
- the stack the header states (`-fstack-usage -fcallgraph-info=su` along the deepest path
  from NAME_step, plus the deepest frame chain of a library function it calls, read from
  newlib's and libgcc's prologues) and the state size (`sizeof NAME_state`).
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# Run as a script, this folder comes first on sys.path and benchmarks/derive.py would
# shadow the `derive` package; drop it before importing.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

import derive  # noqa: E402
from rmfc_codegen import discrete, export  # noqa: E402
from rmfc_codegen.build import build_controller  # noqa: E402
from rmfc_codegen.export import HostController  # noqa: E402
from rmfc_codegen.export.resources import M4_FLAGS  # noqa: E402
from rmfc_codegen.initialise import random_theta0  # noqa: E402

PREFIX = "rmfc_bench"

TIMING_MAIN = r"""
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include <math.h>
#ifdef FLUSH_TO_ZERO
#include <xmmintrin.h>
#endif
#include "PREFIX.h"

static PREFIX_state s;

int main(int argc, char **argv)
{
    int steps = atoi(argv[1]), far = argc > 2 && atoi(argv[2]), k, bad = 0;
    PREFIX_real q[PREFIX_UP_N], qd[PREFIX_UP_N], tau[PREFIX_UP_N];
    struct timespec a, b;
#ifdef FLUSH_TO_ZERO
    _mm_setcsr(_mm_getcsr() | 0x8040); /* FTZ and DAZ */
#endif
    PREFIX_init(&s, 0);
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &a);
    for (k = 0; k < steps; ++k) {
        int i;
        for (i = 0; i < PREFIX_UP_N; ++i) {
            q[i] = (PREFIX_real)(far ? (i % 2 ? -2.9 : 2.9) : -1.3 + 0.2 * sin(0.001 * k + i));
            qd[i] = (PREFIX_real)(far ? (i % 2 ? -2.9 : 2.9) : 0.2 * cos(0.001 * k + i));
        }
        bad += PREFIX_step(&s, q, qd, tau) != 0; /* the k-th sample: t = k Ts in the state */
    }
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &b);
    printf("%.6f %d\n", ((b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec)) / 1e3 / steps,
        bad);
    return 0;
}
"""


def native_us(
    files: dict[str, str],
    steps: int,
    repeats: int,
    flags: tuple[str, ...] = ("-O2",),
    far: bool = False,
) -> float:
    """Best per-step time (us) of NAME_step in a C loop built with gcc `flags` (the package
    with -std=c99 -ffp-contract=off as its Makefile; the loop with POSIX clocks), near the
    rules or (`far`) at a fixed state far from every rule centre."""
    gcc = shutil.which("gcc")
    if gcc is None:
        return float("nan")
    with tempfile.TemporaryDirectory() as tmp:
        export.write_package(files, Path(tmp))
        main = TIMING_MAIN.replace("PREFIX_UP_", PREFIX.upper() + "_").replace("PREFIX", PREFIX)
        (Path(tmp) / "bench.c").write_text(main)
        exe = Path(tmp) / "bench"
        loop_flags = [f for f in flags if f != "-std=c99"]
        subprocess.run([gcc, *flags, "-std=c99", "-ffp-contract=off", "-c", f"{PREFIX}.c"],
                       cwd=tmp, check=True)
        subprocess.run(
            [gcc, *loop_flags, "-D_POSIX_C_SOURCE=199309L", "-o", str(exe), "bench.c",
             f"{PREFIX}.o", "-lm"], cwd=tmp, check=True,
        )
        best = float("inf")
        for _ in range(repeats):
            cmd = [str(exe), str(steps), str(int(far))]
            out = subprocess.run(cmd, capture_output=True, text=True).stdout
            us, bad = out.split()
            if int(bad):
                raise RuntimeError(f"{bad} steps returned an error")
            best = min(best, float(us))
        return best


M4_MAIN = r"""
#include "PREFIX.h"
static PREFIX_state s;
volatile PREFIX_real sink;
int main(void)
{
    int k;
    PREFIX_real q[2] = {(PREFIX_real)-1.3, (PREFIX_real)-1.2};
    PREFIX_real qd[2] = {(PREFIX_real)0.1, (PREFIX_real)0.2}, tau[2];
    PREFIX_init(&s, 0);
    for (k = 0; k < STEPS; ++k) {
        PREFIX_step(&s, q, qd, tau); /* the k-th sample: t = k Ts in the state */
        sink = tau[0];
    }
    return 0;
}
/* No C runtime: qemu-arm starts here; r7 = 1, svc 0 is Linux's exit. */
void _start(void) __attribute__((noreturn));
void _start(void)
{
    register int r0 __asm__("r0") = main();
    register int r7 __asm__("r7") = 1;
    __asm__ volatile("svc 0" : : "r"(r0), "r"(r7));
    for (;;) {}
}
"""


def m4_instructions(files: dict[str, str]) -> float | None:
    """Instructions one NAME_step executes on a Cortex-M4 build (newlib's libm), counted
    under qemu-arm (one trace line per instruction), or None without the tools."""
    gcc, qemu = shutil.which("arm-none-eabi-gcc"), shutil.which("qemu-arm")
    if not (gcc and qemu):
        return None
    counts = {}
    with tempfile.TemporaryDirectory() as tmp:
        export.write_package(files, Path(tmp))
        (Path(tmp) / "m4.c").write_text(M4_MAIN.replace("PREFIX", PREFIX))
        for steps in (1, 3):
            exe = str(Path(tmp) / f"m4_{steps}")
            subprocess.run(
                [gcc, *M4_FLAGS, "-std=c99", "-ffp-contract=off", f"-DSTEPS={steps}",
                 "-nostartfiles", "-o", exe, "m4.c", f"{PREFIX}.c", "-lm", "-lc", "-lnosys"],
                cwd=tmp, check=True, capture_output=True,
            )
            trace = subprocess.Popen(
                [qemu, "-cpu", "max", "-singlestep", "-d", "exec,nochain", "-D", "/dev/stdout",
                 exe], stdout=subprocess.PIPE, text=True,
            )
            counts[steps] = sum(line.startswith("Trace") for line in trace.stdout)
            trace.wait()
    return (counts[3] - counts[1]) / 2


def cffi_us(files: dict[str, str], steps: int, repeats: int) -> float:
    """Best per-step time (us) of NAME_step called from Python through cffi."""
    ctl = HostController(files, PREFIX)
    best = float("inf")
    for _ in range(repeats):
        ctl.init()
        start = time.process_time()
        for k in range(steps):
            ctl.step(k * 1e-3, (-1.3, -1.2), (0.1, 0.2))
        best = min(best, (time.process_time() - start) / steps * 1e6)
    return best


def casadi_vm_us(controller: object, theta0: np.ndarray, steps: int, repeats: int,
                 coupling: float) -> float:
    """Best per-step time (us) of the same step in CasADi's VM (the package's default, the
    implicit step with the package's rho), folded with mapaccum."""
    step = discrete.discrete_step(controller, export.DEFAULT_SAMPLE_TIME, "implicit",
                                  coupling=coupling)
    z, xbar, t = ca.MX.sym("z", step.size1_in(0)), ca.MX.sym("xbar", 4), ca.MX.sym("t")
    z_next, tau = step(z, xbar, t, ca.DM(theta0))
    fold = ca.Function("f", [z, xbar, t], [z_next, tau]).mapaccum("fold", steps, 1)
    k = np.arange(steps)
    xb = np.vstack(
        [-1.3 + 0.2 * np.sin(0.001 * k + i) for i in range(2)]
        + [0.2 * np.cos(0.001 * k + i) for i in range(2)]
    )
    z0 = export.initial_z(controller, theta0, "implicit")
    best = float("inf")
    for _ in range(repeats):
        start = time.process_time()
        fold(z0, xb, (k * 1e-3).reshape(1, -1))
        best = min(best, (time.process_time() - start) / steps * 1e6)
    return best


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--rule-base", default="grid", choices=("grid", "per-joint"))
    args = parser.parse_args(argv)

    arm = derive.paper_arm()
    options = export.ExportOptions(prefix=PREFIX, rule_base=args.rule_base)
    config = export.config_for(arm, options)
    controller = build_controller(config)
    theta0 = random_theta0(config, options.seed)
    coupling = export.step_coupling(arm, controller, options)
    vm = casadi_vm_us(controller, theta0, min(args.steps, 5000), args.repeats, coupling)
    print(
        f"n = 2, rule base {args.rule_base} ({controller.rules} rules/joint), "
        f"{args.steps} steps, best of {args.repeats}, CPU time per step"
    )
    print(
        "| precision | C -O2 (us) | C -O3 -march=native (us) | C via cffi (us) | CasADi VM (us)"
        " | VM / C -O2 |"
    )
    print("|---|---|---|---|---|---|")
    step = discrete.discrete_step(controller, export.DEFAULT_SAMPLE_TIME, "implicit",
                                  coupling=coupling)
    sizes, speed, stated = [], [], []
    ftz = ("-O2", "-DFLUSH_TO_ZERO")
    for precision in export.PRECISIONS:
        opts = export.ExportOptions(prefix=PREFIX, precision=precision, rule_base=args.rule_base)
        data = export.package_data(arm, export.PAPER_ARM_NAME, opts)
        files = export.render_package(data)
        nat = native_us(files, args.steps, args.repeats)
        fast = native_us(files, args.steps, args.repeats, ("-O3", "-march=native"))
        via = cffi_us(files, min(args.steps, 5000), args.repeats)
        print(f"| {precision} | {nat:.2f} | {fast:.2f} | {via:.2f} | {vm:.2f} | {vm / nat:.1f} |")
        far = [native_us(files, args.steps, args.repeats, flags, far)
               for far in (False, True) for flags in (("-O2",), ftz)]
        speed.append(f"| {precision} | " + " | ".join(f"{v:.2f}" for v in far) + " |")
        res, cross = data.resources, data.resources.cross
        m4 = f"| {cross.text} | {cross.data} | {cross.bss} |" if cross else "| - | - | - |"
        sizes.append(
            f"| {precision} | {data.sz_w} | {int(step.sz_w())} | {export.state_bytes(data)} {m4}"
        )
        count = m4_instructions(files)
        counted = f"{count:,.0f}" if count is not None else "-"
        stack = (f"{cross.stack} = {cross.chain_stack} + {cross.library_stack} "
                 f"({' -> '.join(cross.library_path)}); own frame {cross.step_frame}"
                 if cross else "-")
        stated.append(
            f"| {precision} | {res.state_bytes_ilp32} / {res.state_bytes_lp64} | {stack} "
            f"| {res.host_us:.1f} / {nat:.1f} | {res.m4_cycles:,.0f} / {counted} |"
        )
    print(
        "\n| precision | C work (reals) | CasADi VM work of sampled_step (reals) |"
        " NAME_state (bytes, 32-bit) | Cortex-M4 text | data | bss |"
    )
    print("|---|---|---|---|---|---|---|")
    print("\n".join(sizes))
    print("\nC -O2 step (us), near the rules / far from every rule centre, FPU default mode /"
          " flush-to-zero + denormals-are-zero:")
    print("| precision | near | near, FTZ | far | far, FTZ |")
    print("|---|---|---|---|---|")
    print("\n".join(speed))
    print("\nWhat the package states (export.resources) against the measurement:")
    print("| precision | sizeof NAME_state, ILP32 / LP64 (B) | Cortex-M4 stack (B) = chain +"
          " library | host step, estimate / C -O2 (us) | Cortex-M4 cycles, estimate /"
          " qemu-arm instructions |")
    print("|---|---|---|---|---|")
    print("\n".join(stated))
    return 0


if __name__ == "__main__":
    sys.exit(main())
