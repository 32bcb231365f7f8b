"""Benchmark of the exported controller step (issue 4, part 5).

    python3 benchmarks/export_step.py [--steps 20000] [--repeats 5] [--rule-base grid]

Per-step CPU time of `NAME_step` of the exported package, double and float, on this
machine, beside the same step (`export.sampled_step`) in CasADi's virtual machine, as a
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
from rmfc_codegen import export  # noqa: E402
from rmfc_codegen.build import build_controller  # noqa: E402
from rmfc_codegen.export import HostController  # noqa: E402
from rmfc_codegen.initialise import random_theta0  # noqa: E402

PREFIX = "rmfc_bench"

TIMING_MAIN = r"""
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include <math.h>
#include "PREFIX.h"

static PREFIX_state s;

int main(int argc, char **argv)
{
    int steps = atoi(argv[1]), k, bad = 0;
    PREFIX_real q[PREFIX_UP_N], qd[PREFIX_UP_N], tau[PREFIX_UP_N];
    struct timespec a, b;
    PREFIX_init(&s, 0);
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &a);
    for (k = 0; k < steps; ++k) {
        int i;
        for (i = 0; i < PREFIX_UP_N; ++i) {
            q[i] = (PREFIX_real)(-1.3 + 0.2 * sin(0.001 * k + i));
            qd[i] = (PREFIX_real)(0.2 * cos(0.001 * k + i));
        }
        bad += PREFIX_step(&s, q, qd, (PREFIX_real)(k * PREFIX_UP_SAMPLE_TIME), tau) != 0;
    }
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &b);
    printf("%.6f %d\n", ((b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec)) / 1e3 / steps,
        bad);
    return 0;
}
"""


def native_us(
    files: dict[str, str], steps: int, repeats: int, flags: tuple[str, ...] = ("-O2",)
) -> float:
    """Best per-step time (us) of NAME_step in a C loop built with gcc `flags`."""
    gcc = shutil.which("gcc")
    if gcc is None:
        return float("nan")
    with tempfile.TemporaryDirectory() as tmp:
        export.write_package(files, Path(tmp))
        main = TIMING_MAIN.replace("PREFIX_UP_", PREFIX.upper() + "_").replace("PREFIX", PREFIX)
        (Path(tmp) / "bench.c").write_text(main)
        exe = Path(tmp) / "bench"
        subprocess.run(
            [gcc, *flags, "-o", str(exe), "bench.c", f"{PREFIX}.c", "-lm"], cwd=tmp, check=True
        )
        best = float("inf")
        for _ in range(repeats):
            out = subprocess.run([str(exe), str(steps)], capture_output=True, text=True).stdout
            us, bad = out.split()
            if int(bad):
                raise RuntimeError(f"{bad} steps returned an error")
            best = min(best, float(us))
        return best


CORTEX_M4 = ("-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16", "-O2")


def cortex_m4_sizes(files: dict[str, str]) -> tuple[int, int, int] | None:
    """(text, data, bss) bytes of NAME.c built for a Cortex-M4, or None without the
    toolchain."""
    gcc, size = shutil.which("arm-none-eabi-gcc"), shutil.which("arm-none-eabi-size")
    if not (gcc and size):
        return None
    with tempfile.TemporaryDirectory() as tmp:
        for name, text in files.items():
            (Path(tmp) / name).write_text(text)
        obj = Path(tmp) / "step.o"
        subprocess.run([gcc, "-std=c99", *CORTEX_M4, "-c", f"{PREFIX}.c", "-o", str(obj)],
                       cwd=tmp, check=True)
        out = subprocess.run([size, str(obj)], capture_output=True, text=True, check=True)
    text, data, bss = (int(v) for v in out.stdout.splitlines()[1].split()[:3])
    return text, data, bss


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


def casadi_vm_us(controller: object, theta0: np.ndarray, steps: int, repeats: int) -> float:
    """Best per-step time (us) of the same step in CasADi's VM, folded with mapaccum."""
    step = export.sampled_step(controller, export.DEFAULT_SAMPLE_TIME)
    z, xbar, t = ca.MX.sym("z", step.size1_in(0)), ca.MX.sym("xbar", 4), ca.MX.sym("t")
    z_next, tau = step(z, xbar, t, ca.DM(theta0))
    fold = ca.Function("f", [z, xbar, t], [z_next, tau]).mapaccum("fold", steps, 1)
    k = np.arange(steps)
    xb = np.vstack(
        [-1.3 + 0.2 * np.sin(0.001 * k + i) for i in range(2)]
        + [0.2 * np.cos(0.001 * k + i) for i in range(2)]
    )
    z0 = export.initial_z(controller, theta0)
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
    vm = casadi_vm_us(controller, theta0, min(args.steps, 5000), args.repeats)
    print(
        f"n = 2, rule base {args.rule_base} ({controller.rules} rules/joint), "
        f"{args.steps} steps, best of {args.repeats}, CPU time per step"
    )
    print(
        "| precision | C -O2 (us) | C -O3 -march=native (us) | C via cffi (us) | CasADi VM (us)"
        " | VM / C -O2 |"
    )
    print("|---|---|---|---|---|---|")
    step = export.sampled_step(controller, export.DEFAULT_SAMPLE_TIME)
    sizes = []
    for precision in export.PRECISIONS:
        opts = export.ExportOptions(prefix=PREFIX, precision=precision, rule_base=args.rule_base)
        files = export.export_package(arm, export.PAPER_ARM_NAME, opts)
        nat = native_us(files, args.steps, args.repeats)
        fast = native_us(files, args.steps, args.repeats, ("-O3", "-march=native"))
        via = cffi_us(files, min(args.steps, 5000), args.repeats)
        print(f"| {precision} | {nat:.2f} | {fast:.2f} | {via:.2f} | {vm:.2f} | {vm / nat:.1f} |")
        data = export.package_data(arm, export.PAPER_ARM_NAME, opts)
        m4 = cortex_m4_sizes(files)
        m4_cols = " | ".join(str(v) for v in m4) if m4 else "- | - | -"
        sizes.append(
            f"| {precision} | {data.sz_w} | {int(step.sz_w())} | {export.state_bytes(data)} "
            f"| {m4_cols} |"
        )
    print(
        "\n| precision | C work (reals) | CasADi VM work of sampled_step (reals) |"
        " NAME_state (bytes, 32-bit) | Cortex-M4 text | data | bss |"
    )
    print("|---|---|---|---|---|---|---|")
    print("\n".join(sizes))
    return 0


if __name__ == "__main__":
    sys.exit(main())
