"""Run usd-core's UsdValidation framework (every registered validator) on a stage."""

from __future__ import annotations

from dataclasses import dataclass

from pxr import Usd, UsdValidation


@dataclass(frozen=True)
class ValidationFinding:
    """One finding of a UsdValidation validator: who found it, how bad, what, and where (prim
    paths or layer identifiers)."""

    validator: str
    severity: str
    """``error``, ``warning`` or ``info``."""
    message: str
    sites: tuple[str, ...]

    def key(self) -> tuple[str, str]:
        """What identifies a finding across stages (for 'output adds none' comparisons)."""
        return (self.validator, self.message)


_SEVERITY = {
    UsdValidation.ValidationErrorType.Error: "error",
    UsdValidation.ValidationErrorType.Warn: "warning",
    UsdValidation.ValidationErrorType.Info: "info",
}


def validate_stage(stage: Usd.Stage) -> list[ValidationFinding]:
    """All findings of all registered validators, errors first."""
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    findings = []
    for err in UsdValidation.ValidationContext(validators).Validate(stage):
        if err.HasNoError():
            continue
        validator = err.GetValidator()
        name = validator.GetMetadata().name if validator else err.GetName()
        sites = tuple(
            str(site.GetPrim().GetPath()) if site.IsPrim() else str(site.GetLayer().identifier)
            if site.GetLayer() else "" for site in err.GetSites())
        findings.append(ValidationFinding(name, _SEVERITY.get(err.GetType(), "info"),
                                          err.GetMessage(), sites))
    return sorted(findings, key=lambda f: (f.severity != "error", f.validator))


def validation_errors(stage: Usd.Stage) -> list[ValidationFinding]:
    """The findings of :func:`validate_stage` that are errors."""
    return [f for f in validate_stage(stage) if f.severity == "error"]
