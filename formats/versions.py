"""Format names and versions, and the rule for reading them.

Every nsr file carries ``format`` and ``format_version`` ("MAJOR.MINOR"). A reader refuses an unknown
format or a different major version, and warns on a newer minor version (fields it does not know are
ignored; fields it knows keep their meaning within a major version).
"""

from __future__ import annotations

import warnings

from formats.errors import FormatError

SPEC_VERSION = "1.6"  # docs/certificate-spec.md: the certificate nsr-certify checks
MANIFEST_FORMAT = "nsr-manifest"
MANIFEST_VERSION = "1.4"
REPORT_FORMAT = "nsr-report"
REPORT_VERSION = "1.5"
MODEL_DOMAIN = "nsr"  # ONNX metadata: nsr.format / nsr.format_version
MODEL_FORMAT = "nsr-model"
MODEL_VERSION = "1.0"


class NewerMinorVersion(UserWarning):
    """A file written by a newer nsr of the same major version."""


def check_version(file: str, fmt: object, version: object, want_fmt: str, want_version: str) -> None:
    if fmt != want_fmt:
        raise FormatError(file, "format", f"must be '{want_fmt}', got {fmt!r}")
    if not isinstance(version, str) or version.count(".") != 1:
        raise FormatError(file, "format_version", f"must be a 'MAJOR.MINOR' string, got {version!r}")
    try:
        major, minor = (int(p) for p in version.split("."))
    except ValueError:
        raise FormatError(file, "format_version", f"must be a 'MAJOR.MINOR' string, got {version!r}") from None
    want_major, want_minor = (int(p) for p in want_version.split("."))
    if major != want_major:
        raise FormatError(
            file,
            "format_version",
            f"major version {major} is not supported (this nsr reads {want_major}.x)",
        )
    if minor > want_minor:
        warnings.warn(
            f"{file}: format_version {version} is newer than {want_version}; unknown fields are ignored",
            NewerMinorVersion,
            stacklevel=3,
        )
