"""nsr's case library: systems, pairs, and the audit of their declared constants.

Users write their own systems against this API (see ``cases.system``); ``cases.load`` resolves a
built-in name, ``package.module:attr`` or ``path/file.py:attr`` to a :class:`Pair`.
No torch here: dynamics take the array module as an argument.
"""

from cases.registry import BUILTIN, CaseError, load, source_sha256
from cases.system import Box, Lipschitz, Pair, Projection, System, projection

__all__ = [
    "BUILTIN",
    "Box",
    "CaseError",
    "Lipschitz",
    "Pair",
    "Projection",
    "System",
    "load",
    "projection",
    "source_sha256",
]
