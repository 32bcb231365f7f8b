"""What every command shares: resolving an arm argument and checking an output folder, both
before any long work starts, each failure one message naming the argument."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import derive
from rmfc_codegen.errors import UserError


def load_arm_argument(spec: str, what: str = "arm") -> tuple[Path, derive.Arm]:
    """(path, Arm) of a .toml or .urdf file or the name of a shipped arm."""
    path = derive.arm_path(spec)
    if not path.is_file():
        raise UserError(f"{what}: no such file or shipped arm {spec!r}")
    try:
        return path, derive.load_any(path)
    except derive.ArmError as exc:
        raise UserError(str(exc)) from None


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
