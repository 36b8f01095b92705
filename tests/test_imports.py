"""The certifier side never imports torch (a fresh interpreter proves it)."""

import subprocess
import sys

CODE = """
import sys
import formats, cases, certifier, simulate
import formats.manifest, formats.model, formats.certificate, formats.network
import cases.audit, cases.cli, cases.demo, cases.linear, cases.vehicle, cases.double_pendulum
import certifier.load, certifier.bounds.lipschitz, certifier.cover.grids, certifier.checks, certifier.run.engine
import certifier.report, certifier.cli
import simulate.run, simulate.cli
for name in cases.BUILTIN:
    cases.load(name)
assert 'torch' not in sys.modules, [m for m in sys.modules if m.startswith('torch')]
print('ok')
"""


def test_certifier_side_imports_without_torch():
    out = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
