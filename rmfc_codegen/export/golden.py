"""The committed packages of the paper's arm under `generated/` (the golden files).

Owns no equation: `generated_files` exports the paper arm in double and in float with the
default options, `update_generated` rewrites the folder (`python -m rmfc_codegen.export
--update-generated`), and tests/test_export.py compares the two byte for byte.
"""

from __future__ import annotations

from pathlib import Path

from derive import paper_arm
from rmfc_codegen.export.options import ExportOptions
from rmfc_codegen.export.package import export_package, write_package

# generated/ of a source checkout (this package's repository); an installed copy has none,
# so the tests and --update-generated name the folder (default: ./generated).
_SOURCE_GENERATED = Path(__file__).resolve().parents[2] / "generated"
GENERATED_DIR = _SOURCE_GENERATED if _SOURCE_GENERATED.is_dir() else Path("generated")
PAPER_ARM_NAME = "paper_2link.toml"


def paper_packages() -> dict[str, ExportOptions]:
    """Folder under generated/ -> options of the committed paper-arm packages."""
    return {
        "rmfc_paper_double": ExportOptions(prefix="rmfc_paper", precision="double"),
        "rmfc_paper_float": ExportOptions(prefix="rmfc_paper", precision="float"),
    }


def generated_files() -> dict[str, dict[str, str]]:
    """Folder -> file -> text of every committed package, regenerated now."""
    arm = paper_arm()
    return {
        folder: export_package(arm, PAPER_ARM_NAME, opts)
        for folder, opts in paper_packages().items()
    }


def update_generated(root: Path = GENERATED_DIR) -> list[Path]:
    """Rewrite generated/ from the current code; return the written files."""
    written = []
    for folder, files in generated_files().items():
        target = root / folder
        if target.exists():
            for stale in target.iterdir():
                if stale.is_file() and stale.name not in files:
                    stale.unlink()
        written += write_package(files, target)
    return written
