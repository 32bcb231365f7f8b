"""What every command shares: resolving an arm argument and checking an output folder, both
before any long work starts, each failure one message naming the argument; and the folder's
manifest (`.rmfc-manifest.json`), so that no command replaces a file it did not write unless
asked (`--force`) and a re-run into its own folder never mixes runs (`claim_output_dir`)."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import derive
from rmfc_codegen import export
from rmfc_codegen.config import RULE_BASES
from rmfc_codegen.errors import UserError
from rmfc_codegen.experiments import presets, runner
from rmfc_codegen.experiments.writer import write_text


def load_arm_argument(spec: str, what: str = "arm",
                      args: argparse.Namespace | None = None) -> tuple[Path, derive.Arm]:
    """(path, Arm) of a .toml or .urdf file or the name of a shipped arm; ``args``: the
    parsed command line, whose --tip, --base and --lock select a URDF's chain."""
    path = derive.arm_path(spec)
    if not path.is_file():
        raise UserError(f"{what}: no such file or shipped arm {spec!r}")
    try:
        return path, derive.load_any(path, **selection_of(args))
    except derive.ArmError as exc:
        raise UserError(str(exc)) from None


def add_selection_arguments(p: argparse.ArgumentParser) -> None:
    """--tip, --base, --lock: which serial chain of a URDF tree is the arm
    (`derive.urdf_chain`)."""
    p.add_argument("--tip", metavar="LINK",
                   help="URDF: the chain ends at this link (default: the end of the one path "
                        "of moving joints); everything below it is merged into it")
    p.add_argument("--base", metavar="LINK",
                   help="URDF: the chain starts at this link (default: the root); joints "
                        "above it are locked")
    p.add_argument("--lock", metavar="JOINT[=VALUE]", action="append", default=[],
                   help="URDF: fix this joint at VALUE (default 0, or the middle of its range "
                        "when 0 is outside it) and merge its links; repeatable")


def _lock_value(text: str) -> tuple[str, float | None]:
    name, sep, value = text.partition("=")
    if not name:
        raise UserError(f"--lock {text!r}: expected JOINT or JOINT=VALUE")
    if not sep:
        return name, None
    try:
        return name, float(value)
    except ValueError:
        raise UserError(f"--lock {text!r}: VALUE must be a number, got {value!r}") from None


def selection_of(args: argparse.Namespace | None) -> dict:
    """The keyword arguments of `derive.load_any` from --tip, --base, --lock (none given:
    an empty dict, so a TOML arm loads as before)."""
    if args is None:
        return {}
    out = {key: getattr(args, key, None) for key in ("tip", "base")}
    out = {k: v for k, v in out.items() if v is not None}
    locks = getattr(args, "lock", None) or []
    if locks:
        out["lock"] = dict(_lock_value(text) for text in locks)
    return out


def arm_limits(arm: derive.Arm) -> tuple[tuple[float, float] | None, ...] | None:
    """The joint ranges an arm's links give (None if none does), for the design."""
    limits = tuple(link.range for link in arm.links)
    return limits if any(v is not None for v in limits) else None


def prepare_output_dir(out: str | Path, option: str = "--out") -> Path:
    """Create the output folder now (with its parents) and prove it writable, so that a bad
    location fails before the simulation instead of after it."""
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise UserError(f"{option} {out}: exists and is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".rmfc-write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        with contextlib.suppress(OSError):
            path.rmdir()  # only if we just made it and it is empty
        raise UserError(f"{option} {out}: cannot write there ({exc.strerror or exc})") from None
    return path


# --- what a command may write into its folder -----------------------------------------------

MANIFEST = ".rmfc-manifest.json"


@dataclass
class OutputClaim:
    """A folder a command is about to write `planned` (paths relative to it) into, checked:
    none of them is a file this command did not write in an earlier run (`.rmfc-manifest.json`
    lists, per command, what it wrote), unless forced. `commit(written)` removes what the
    earlier run of the same command wrote and this one did not (so runs never mix) and records
    the new list."""

    path: Path
    command: str
    previous: list[str]
    others: dict[str, list[str]]

    def commit(self, written: Iterable[Path | str]) -> Path:
        """Remove stale files of the earlier run of this command, write the manifest."""
        names = sorted({_relative(self.path, p) for p in written})
        for stale in sorted(set(self.previous) - set(names)):
            target = self.path / stale
            with contextlib.suppress(FileNotFoundError):
                target.unlink()
            with contextlib.suppress(OSError):  # an emptied run folder of our own
                if target.parent != self.path:
                    target.parent.rmdir()
        commands = {c: [f for f in files if f not in names] for c, files in self.others.items()}
        commands[self.command] = names
        data = {"written_by": "rmfc", "commands": {c: f for c, f in commands.items() if f}}
        return write_text(self.path / MANIFEST, json.dumps(data, indent=2) + "\n")


def _relative(root: Path, path: Path | str) -> str:
    """`path` (written as root / name, or given as name) relative to the folder."""
    try:
        return Path(path).relative_to(root).as_posix()
    except ValueError:
        return Path(path).as_posix()


def read_manifest(path: Path) -> dict[str, list[str]]:
    """command -> files it wrote into the folder `path` (empty without a readable manifest)."""
    try:
        data = json.loads((path / MANIFEST).read_text())
        return {str(c): [str(f) for f in files] for c, files in data["commands"].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}


def claim_output_dir(out: str | Path, command: str, planned: Iterable[str], *,
                     force: bool = False, option: str = "--out",
                     owned: Iterable[str] = ()) -> OutputClaim:
    """Prepare the folder (`prepare_output_dir`) and refuse, in one message, to replace any
    existing file of `planned` that this command did not write there itself (its manifest),
    unless `force`. `owned`: further names this command writes in other runs (other
    scenarios); under `force` they count as its own, so a forced re-run does not mix runs."""
    path = prepare_output_dir(out, option)
    manifest = read_manifest(path)
    previous = list(manifest.pop(command, []))
    planned = list(planned)
    foreign = [name for name in planned if (path / name).exists() and name not in previous]
    if foreign and not force:
        shown = ", ".join(foreign[:4]) + (f" and {len(foreign) - 4} more" if len(foreign) > 4
                                          else "")
        raise UserError(f"{option} {out}: would replace {shown}, which `rmfc {command}` did not "
                        "write there; choose another folder, or pass --force to replace them")
    if force:
        previous += [name for name in (*planned, *owned)
                     if (path / name).is_file() and name not in previous]
    return OutputClaim(path, command, previous, manifest)


def add_plant_arguments(p: argparse.ArgumentParser) -> None:
    """--plant, --payload, --mass-scale, --viscous, --coulomb, --armature: the arm being
    controlled, which need not be the design model (issue 11; `experiments.perturb`).
    Nothing of it reaches the controller."""
    p.add_argument("--plant", metavar="ARM",
                   help="the arm being controlled (file or shipped name; default: the "
                        "paper's real arm for paper_2link_nominal, else ARM itself)")
    p.add_argument("--payload", type=float_argument, default=0.0, metavar="KG",
                   help="point mass at the plant's last link, kg (default 0)")
    p.add_argument("--mass-scale", type=float_argument, default=1.0,
                   help="every plant link's mass and inertia times this (default 1)")
    for name, unit in (("viscous", "N m s/rad"), ("coulomb", "N m"), ("armature", "kg m^2")):
        p.add_argument(f"--{name}", type=float_argument, nargs="+", metavar="VALUE",
                       help=f"plant joint {name} {'friction ' if name != 'armature' else ''}"
                            f"per joint, {unit} (default 0)")


def centred_arms(model: object, plant: object | None) -> tuple[object, object, tuple[float, ...]]:
    """`presets.centred_arms`: the joints whose range keeps 0 too close to a limit (or whose
    axes would align at 0) measured from a centre, so that the default reference swings
    inside every range; says so on stderr, since q is then reported from that centre."""
    model, plant, zeros = presets.centred_arms(model, plant)
    if any(zeros):
        shown = ", ".join(f"{z:.4g}" for z in zeros)
        print(f"rmfc: joints measured from their reference centres ({shown}); q in the "
              "outputs is q_urdf - centre (run.json: joint_zeros)", file=sys.stderr)
    return model, plant, zeros


def add_force_argument(p: argparse.ArgumentParser) -> None:
    """--force: replace files in the output folder that this command did not write."""
    p.add_argument("--force", action="store_true",
                   help="replace files in the output folder that an earlier run of this "
                        f"command did not write (it lists its own in {MANIFEST})")


def float_argument(text: str) -> float:
    """argparse type of a number option: any float, negative ones included (argparse's own
    check then reports a bad value as one line, and our bounds name the range)."""
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def announce_backend(backend: str | None) -> str:
    """The backend a run will use; says so on stderr when no C compiler is there and the run
    falls back to CasADi's virtual machine (about ten times slower)."""
    if backend is not None:
        return backend
    chosen = runner.default_backend()
    if chosen == "vm":
        print("rmfc: no C compiler found ($CC, cc or gcc): simulating on CasADi's virtual "
              "machine, about ten times slower than the compiled driver; install gcc or set CC",
              file=sys.stderr)
    return chosen


def add_controller_arguments(p: argparse.ArgumentParser) -> None:
    """The exported controller's options, shared by `export-c` and `sampled`: precision,
    sample time, rule base, seed and theta0, with their defaults in the help."""
    p.add_argument("--precision", choices=export.PRECISIONS, default="double",
                   help="double (default) or float (single precision throughout)")
    p.add_argument("--sample-time", type=float_argument, default=export.DEFAULT_SAMPLE_TIME,
                   help=f"sample period Ts in s (default {export.DEFAULT_SAMPLE_TIME:g})")
    p.add_argument("--rule-base", choices=RULE_BASES, default="per-joint",
                   help="per-joint (default, as generate and simulate: K^2 rules per joint) or "
                        "grid (the paper's K^(2n) rules, n <= 3)")
    p.add_argument("--seed", type=int, default=export.DEFAULT_SEED,
                   help=f"seed of the random theta0 (default {export.DEFAULT_SEED})")
    p.add_argument("--vartheta-leak", type=float_argument, default=0.0, metavar="L",
                   help="leakage of vartheta toward vartheta0 that acts inside the dead zone "
                        "too, 1/s (default 0: the paper's law); with --omega-min it keeps "
                        "long noisy runs from drifting (docs/discrete-rmfc.md, Long runs)")
    p.add_argument("--omega-min", type=float_argument, nargs="+", metavar="W",
                   help="lower bound of the omega box per joint (default: the design's; "
                        "the paper's 0.01)")
    p.add_argument("--theta0", choices=export.THETA0_SOURCES, default="random",
                   help="random (paper Section V, default) or fitted to the arm file's model "
                        "(Remark 4)")
