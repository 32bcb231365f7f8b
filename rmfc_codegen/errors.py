"""The library's exceptions: one small hierarchy, imported by every stage and by nothing else.

Every error caused by the user's input (an option, a configuration value, an arm setup, an
experiment, an export option) is an `RmfcError`: the command line (`rmfc_codegen.cli`) prints
its message as one line and exits with code 2. The library never imports the command line.
The derive stage, which comes before this package, has its own `derive.ArmError` for arm
files; the command line treats it the same way.

Failures that are not the user's input (a compiler that fails, CasADi output of an
unexpected shape) are not `RmfcError`s: they keep their own types (`compile.CompileError`,
`export.ExportError`) and the command line reports them as such.
"""

from __future__ import annotations


class RmfcError(ValueError):
    """A problem with the user's input: one message naming the field and the bound it broke.

    A ValueError, so that callers that validated with ValueError before keep working."""


class UserError(RmfcError):
    """Bad input that belongs to no stage in particular (an option, a path, an output)."""


class ConfigError(RmfcError):
    """A configuration value out of its bounds (`config.validate_config`)."""


class ArmSetupError(RmfcError):
    """Bad input for the RMFC of an arbitrary arm (`design`): joint ranges, reference model,
    rule base, labels."""


class GenerateError(RmfcError):
    """Options of C generation out of their bounds (`generate`)."""


class ExperimentError(RmfcError):
    """An experiment that cannot run as specified (`experiments`): horizon, step, seed,
    backend, scenario, outputs."""


class ExportOptionsError(RmfcError):
    """An export option out of its bounds (`export`): prefix, precision, sample time."""


class CampaignError(RmfcError):
    """A campaign spec that cannot run as written (`experiments.campaign`): an unknown field,
    a value out of its bound, an axis that does not fit the sampling."""
