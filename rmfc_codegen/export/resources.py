"""What one exported step costs (issue 18, item 5): state size, stack, flash and time.

Owns no equation. Computed at export time for the package being exported and printed in
its header and README (`Resources`); `benchmarks/export_step.py` measures the same figures
on this machine and under qemu-arm, beside these estimates:
- `state_bytes`: sizeof(NAME_state), exactly, from the C layout rules of its members, for
  4-byte pointers (Cortex-M4, any ILP32 target) and 8-byte pointers (x86-64, LP64);
- `operation_counts` and `time_estimates`: the step's arithmetic operations (its SX
  expansion, both branches of every dead-zone switch: the worst case) times a cost per
  operation (`HOST_NS`, `M4_CYCLES`, calibrated by the benchmark; about +-30 %);
- `cross_figures` (where arm-none-eabi-gcc is installed): text / data / bss of NAME.c for
  the Cortex-M4, and the worst-case stack of NAME_step's call chain: the frames of
  `-fstack-usage -fcallgraph-info=su` along the deepest path from NAME_step, plus the
  deepest frame chain of any library function the object calls (newlib's libm and libc,
  libgcc's soft-float helpers), read from the libraries' own prologues (`library_depths`);
- `budget_warnings`: the step slower than the sample period, or the state larger than a
  bound (`DEFAULT_MAX_STATE_BYTES`).
"""

from __future__ import annotations

import functools
import re
import shutil
import subprocess
import tempfile
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import casadi as ca

M4_FLAGS = ("-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16", "-O2")
DEFAULT_MAX_STATE_BYTES = 65536  # `--max-state-bytes`: a warning above it
M4_CLOCK_HZ = 168e6  # the clock the README's Cortex-M4 time is stated at (STM32F4-class)

# Operation classes of the step's SX expansion; the rest of the arithmetic is "basic".
FREE_OPS = frozenset({ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST, ca.OP_PARAMETER,
                      ca.OP_IF_ELSE_ZERO})  # if_else_zero: the switch's select, not in the C
OP_CLASS = {ca.OP_SQRT: "sqrt", ca.OP_DIV: "div", ca.OP_EXP: "call", ca.OP_SIN: "call",
            ca.OP_COS: "call", ca.OP_TANH: "call"}

# Cost per operation. Host: ns, x86-64 gcc -O2 (fit to the paper arm's measured step,
# benchmarks/export_step.py). Cortex-M4: cycles, from qemu-arm's count of the executed
# instructions of the newlib build (CPI 1): float FPv4 single precision (a basic operation
# with its loads and stores about 3 instructions, vsqrt / vdiv 14 cycles, expf about 75),
# double all in software (libgcc's __aeabi_dadd / dmul: about 43 per operation, newlib's
# sqrt 830).
HOST_NS = {
    "double": {"basic": 0.16, "sqrt": 1.0, "div": 1.0, "call": 10.0},
    "float": {"basic": 0.16, "sqrt": 1.0, "div": 1.0, "call": 10.0},
}
HOST_CACHE_BYTES = 262144  # a state above it misses the host's L2: HOST_SLOWDOWN per operation
HOST_SLOWDOWN = 1.75  # 3-joint grid, 1.8 MB state: 612 us measured, 337 us at the in-cache cost
M4_CYCLES = {
    "double": {"basic": 43.0, "sqrt": 830.0, "div": 500.0, "call": 2500.0},
    "float": {"basic": 2.9, "sqrt": 16.0, "div": 16.0, "call": 75.0},
}


@dataclass(frozen=True)
class CrossFigures:
    """NAME.c for the Cortex-M4 (arm-none-eabi-gcc `M4_FLAGS`): sizes and stack, bytes."""

    compiler: str  # `arm-none-eabi-gcc -dumpversion`
    text: int
    data: int
    bss: int
    step_frame: int  # NAME_step's own frame
    chain_stack: int  # deepest path of the object's own call graph from NAME_step
    library_stack: int  # deepest frame chain of a library function the object calls
    library_path: tuple[str, ...]  # that chain, outermost first

    @property
    def stack(self) -> int:
        """Worst-case stack of one NAME_step call (the object's chain plus the library's)."""
        return self.chain_stack + self.library_stack


@dataclass(frozen=True)
class Resources:
    """The figures a package states about itself (header and README)."""

    state_bytes_ilp32: int
    state_bytes_lp64: int
    operations: tuple[tuple[str, int], ...]  # (class, count), worst case
    host_us: float
    m4_cycles: float
    cross: CrossFigures | None  # None: no arm-none-eabi-gcc at export time

    @property
    def m4_us(self) -> float:
        """The Cortex-M4 estimate in microseconds at `M4_CLOCK_HZ`."""
        return self.m4_cycles / M4_CLOCK_HZ * 1e6


def state_bytes(
    real_bytes: int, n_z: int, sz_w: int, sz_iw: int, pointer_bytes: int, n: int
) -> int:
    """sizeof(NAME_state) by C's layout rules: z[N_Z], theta0 (a pointer), k (unsigned long
    long, 8-byte aligned on the Cortex-M4's EABI and on LP64), limits (4 N reals),
    q_last[N], rejected and missed (unsigned long: the pointer's size on ILP32 and LP64),
    saturated[N] (unsigned long, issue 11), has_last (int), z_next[N_Z], w[SZ_W], iw[SZ_IW]
    (absent if 0), each member at a multiple of its alignment, the whole rounded up to the
    largest alignment."""
    members = [(real_bytes * n_z, real_bytes), (pointer_bytes, pointer_bytes), (8, 8),
               (real_bytes * 4 * n, real_bytes), (real_bytes * n, real_bytes),
               (pointer_bytes, pointer_bytes), (pointer_bytes, pointer_bytes),
               (pointer_bytes * n, pointer_bytes), (4, 4),
               (real_bytes * n_z, real_bytes), (real_bytes * sz_w, real_bytes)]
    if sz_iw:
        members.append((4 * sz_iw, 4))
    offset = 0
    for size, align in members:
        offset = -(-offset // align) * align + size
    largest = max(align for _, align in members)
    return -(-offset // largest) * largest


def operation_counts(step: ca.Function) -> dict[str, int]:
    """Arithmetic operations of one step by class (basic, sqrt, div, call), counted on the
    SX expansion of `step` (both branches of a switch: the worst case, every joint adapts)."""
    sx = step.expand()
    ops = Counter(sx.instruction_id(k) for k in range(sx.n_instructions()))
    counts = {"basic": 0, "sqrt": 0, "div": 0, "call": 0}
    for op, count in ops.items():
        if op not in FREE_OPS:
            counts[OP_CLASS.get(op, "basic")] += count
    return counts


def time_estimates(
    counts: dict[str, int], precision: str, state_bytes: int = 0
) -> tuple[float, float]:
    """(host microseconds, Cortex-M4 cycles) of one step from its operation counts (the
    host figure times HOST_SLOWDOWN for a state larger than HOST_CACHE_BYTES)."""
    host = sum(counts[c] * HOST_NS[precision][c] for c in counts) / 1e3
    if state_bytes > HOST_CACHE_BYTES:
        host *= HOST_SLOWDOWN
    m4 = sum(counts[c] * M4_CYCLES[precision][c] for c in counts)
    return host, m4


def _run(args: list[str], cwd: str | None = None) -> str:
    """stdout of a tool that must succeed."""
    return subprocess.run(args, cwd=cwd, capture_output=True, text=True, check=True).stdout


def _frame_bytes(op: str, args: str) -> int:
    """Bytes one Thumb-2 instruction takes off the stack (push, vpush, sub sp / stmdb sp!)."""
    regs = args.split("}")[0]
    if op.startswith("push") or (op.startswith("stmdb") and args.startswith("sp!")):
        return 4 * len(re.findall(r"\b(?:r\d+|lr|fp|ip)\b", regs))
    if op.startswith("vpush"):
        total = 0
        for kind, first, last in re.findall(r"([sd])(\d+)(?:-[sd](\d+))?", regs):
            total += (int(last or first) - int(first) + 1) * (8 if kind == "d" else 4)
        return total
    if op.startswith("sub") and re.match(r"sp, (sp, )?#", args):
        return int(args.split("#")[1].split()[0], 0)
    return 0


@functools.lru_cache(maxsize=8)
def library_frames(archive: str) -> dict[str, tuple[int, frozenset[str]]]:
    """Function -> (bytes its instructions take off the stack, the symbols it branches to),
    from the disassembly of a static library (every push / vpush / sub sp counted)."""
    out: dict[str, tuple[int, set[str]]] = {}
    current = None
    for line in _run([_tool("objdump"), "-d", archive]).splitlines():
        head = re.match(r"^[0-9a-f]+ <([^>]+)>:", line)
        if head:
            current = head.group(1)
            out.setdefault(current, (0, set()))
            continue
        fields = line.split("\t")
        if current is None or len(fields) < 3:
            continue
        op, args = fields[2].strip(), fields[3] if len(fields) > 3 else ""
        frame, calls = out[current]
        target = re.search(r"<([^>+]+)", args)
        if op.startswith("b") and target and target.group(1) != current:
            calls.add(target.group(1))
        out[current] = (frame + _frame_bytes(op, args), calls)
    return {name: (frame, frozenset(calls)) for name, (frame, calls) in out.items()}


def library_depth(name: str, frames: dict) -> tuple[int, tuple[str, ...]]:
    """The deepest frame chain (bytes, names) from library function `name`."""
    best: dict[str, tuple[int, tuple[str, ...]]] = {}

    def depth(f: str, seen: frozenset[str]) -> tuple[int, tuple[str, ...]]:
        if f not in frames or f in seen:
            return 0, ()
        if f in best:
            return best[f]
        own, calls = frames[f]
        below = max((depth(c, seen | {f}) for c in calls), default=(0, ()))
        best[f] = (own + below[0], (f, *below[1]))
        return best[f]

    return depth(name, frozenset())


def _tool(name: str) -> str:
    """The path of arm-none-eabi-`name` (objdump, size, nm)."""
    return shutil.which(f"arm-none-eabi-{name}") or f"arm-none-eabi-{name}"


def _call_graph(ci_text: str) -> tuple[dict[str, int], dict[str, set[str]], dict[str, str]]:
    """Frames (bytes), edges and plain names of the nodes of a -fcallgraph-info=su file."""
    frames, edges, names = {}, {}, {}
    for title, label in re.findall(r'node: \{ title: "([^"]+)" label: "([^"]*)"', ci_text):
        names[title] = label.split("\\n")[0].replace("__builtin_", "")
        size = re.search(r"\\n(\d+) bytes", label)
        if size:
            frames[title] = int(size.group(1))
    for src, dst in re.findall(r'edge: \{ sourcename: "([^"]+)" targetname: "([^"]+)"', ci_text):
        edges.setdefault(src, set()).add(dst)
    return frames, edges, names


def cross_figures(files: dict[str, str], prefix: str) -> CrossFigures | None:
    """Size and stack of NAME.c for the Cortex-M4, or None without arm-none-eabi-gcc."""
    gcc = shutil.which("arm-none-eabi-gcc")
    if gcc is None or shutil.which("arm-none-eabi-objdump") is None:
        return None
    return _cross_figures(gcc, files[f"{prefix}.h"], files[f"{prefix}.c"], prefix)


@functools.lru_cache(maxsize=16)
def _cross_figures(gcc: str, header: str, source: str, prefix: str) -> CrossFigures:
    """`cross_figures` of one header and source (cached: the export renders twice)."""
    with tempfile.TemporaryDirectory() as tmp:
        Path(tmp, f"{prefix}.h").write_text(header)
        Path(tmp, f"{prefix}.c").write_text(source)
        _run([gcc, "-std=c99", "-ffp-contract=off", *M4_FLAGS, "-fstack-usage",
              "-fcallgraph-info=su", "-c", f"{prefix}.c", "-o", "k.o"], cwd=tmp)
        ci = Path(tmp, "k.ci").read_text()
        size = _run([_tool("size"), "k.o"], cwd=tmp).splitlines()[1].split()
        undefined = _run([_tool("nm"), "-u", "k.o"], cwd=tmp).split()[1::2]
    frames, edges, _ = _call_graph(ci)
    step = f"{prefix}_step"

    def chain(node: str, seen: frozenset[str]) -> int:
        below = [chain(c, seen | {node}) for c in edges.get(node, ()) if c not in seen]
        return frames.get(node, 0) + max(below, default=0)

    libraries = {}
    for lib in ("libm.a", "libc.a"):
        libraries.update(library_frames(_run([gcc, *M4_FLAGS, f"-print-file-name={lib}"]).strip()))
    libraries.update(library_frames(_run([gcc, *M4_FLAGS, "-print-libgcc-file-name"]).strip()))
    deepest = max((library_depth(sym, libraries) for sym in sorted(undefined)), default=(0, ()))
    return CrossFigures(
        compiler=_run([gcc, "-dumpversion"]).strip(),
        text=int(size[0]), data=int(size[1]), bss=int(size[2]),
        step_frame=frames.get(step, 0), chain_stack=chain(step, frozenset()),
        library_stack=deepest[0], library_path=deepest[1],
    )


def budget_warnings(resources: Resources, sample_time: float, max_state_bytes: int) -> list[str]:
    """The export's warnings: the estimated host step longer than the sample period, the
    state (ILP32, the larger on LP64 too) above `max_state_bytes`."""
    warnings = []
    if resources.host_us * 1e-6 > sample_time:
        warnings.append(
            f"the step takes about {resources.host_us:.0f} us on a host (estimate), longer "
            f"than the sample period {sample_time * 1e6:.0f} us"
        )
    if resources.state_bytes_ilp32 > max_state_bytes:
        warnings.append(
            f"NAME_state is {resources.state_bytes_ilp32} bytes, more than --max-state-bytes "
            f"{max_state_bytes}"
        )
    return warnings
