"""On-disk cache of derived models.

Key: SHA-256 of the arm's canonical JSON, the package version, the derivation code and the
model format, so an edited arm, a new release or an edited derivation never reuses an old
entry. Entry: one file ``<key>.json``
holding a SHA-256 checksum line and the JSON payload. Writes go to a unique temporary file
in the same directory followed by ``os.replace`` (atomic on POSIX), so a reader sees either
no entry or a complete one, and two processes deriving the same arm at once each write a
complete file and the last rename wins (both contents are identical). A read whose checksum,
key or structure does not match is treated as a miss: the entry is rebuilt, never used.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import tempfile
from importlib.metadata import version
from pathlib import Path
from typing import Any

from .arm import LIMIT_FIELDS, Arm, arm_to_mapping

# Bump when the model format or the derivation changes what it produces.
FORMAT = 2  # 2: H by CRBA, C qd by RNEA (`derive.recursive`); C in its own entry
# The modules whose code the key hashes: everything between an Arm and its model.
DERIVATION_MODULES = ("arm.py", "derivation.py", "dh.py", "model.py", "recursive.py")


def package_version() -> str:
    """The installed package's version (part of the cache key)."""
    try:
        return version("rmfc-codegen")
    except Exception:  # not installed (running from a source tree)
        return "0+unknown"


def default_cache_dir() -> Path:
    """``$RMFC_CACHE_DIR/derive`` if set, else ``~/.cache/rmfc-codegen/derive``."""
    root = os.environ.get("RMFC_CACHE_DIR")
    if root:
        return Path(root) / "derive"
    return Path.home() / ".cache" / "rmfc-codegen" / "derive"


@functools.cache
def derivation_code_hash() -> str:
    """Hash of the code that turns an arm into a model: an edited derivation in a development
    checkout (same package version) must not be served a model the old code derived."""
    here = Path(__file__).parent
    digest = hashlib.sha256()
    for name in DERIVATION_MODULES:
        digest.update((here / name).read_bytes())
    return digest.hexdigest()


def arm_key(arm: Arm, part: str = "dynamics") -> str:
    """Content hash of the arm (names included: they appear in generated source; joint
    limits left out: they do not enter the dynamics) and of which ``part`` of the model the
    entry holds ("dynamics": H, C qd, g; "christoffel": the C matrix, derived on request)."""
    data = arm_to_mapping(arm)
    data["links"] = [{k: v for k, v in link.items() if k not in LIMIT_FIELDS}
                     for link in data["links"]]
    blob = json.dumps({"arm": data, "version": package_version(),
                       "code": derivation_code_hash(), "format": FORMAT, "part": part},
                      sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()


def _checksum(payload: str) -> str:
    return hashlib.sha256(payload.encode()).hexdigest()


def read(directory: Path, key: str) -> dict[str, Any] | None:
    """The cached payload for ``key``, or None if absent, partial or corrupt."""
    path = directory / f"{key}.json"
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        return None
    header, sep, payload = text.partition("\n")
    if not sep or header != _checksum(payload):
        return None
    try:
        data = json.loads(payload)
    except ValueError:
        return None
    if not isinstance(data, dict) or data.get("key") != key or data.get("format") != FORMAT:
        return None
    return data


def write(directory: Path, key: str, data: dict[str, Any]) -> Path | None:
    """Store ``data`` atomically; returns the path, or None if the directory is unusable
    (a read-only cache must not stop a derivation)."""
    payload = json.dumps({**data, "key": key, "format": FORMAT}, separators=(",", ":"))
    try:
        directory.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{key[:16]}.", suffix=".tmp", dir=directory)
    except OSError:
        return None
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(_checksum(payload) + "\n" + payload)
            f.flush()
            os.fsync(f.fileno())
        final = directory / f"{key}.json"
        os.replace(tmp, final)
        return final
    except OSError:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        return None
