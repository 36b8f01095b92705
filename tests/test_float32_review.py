"""A hostile review of the float32-order repair (issue 16 item 1): two holes, now refused.

Each finding has a test of what onnxruntime does (it pins the attack) and a test of what nsr does (red
before the repair: nsr accepted the file, and the first one got a false PASS).

1. Subnormal weights under flush-to-zero. The spec's rounding section says an underflowing operation
   errs by at most 2**-126 "also when the runtime flushes subnormals to zero". That holds for results
   but not for operands: with denormals-are-zero (onnxruntime's documented session option
   ``session.set_denormal_as_zero``, or a process whose MXCSR has FTZ/DAZ set, e.g. after
   ``torch.set_flush_denormal(True)`` or a library built with -ffast-math) a subnormal *weight* is read
   as 0, and its product with a large intermediate (2**126 here) is lost: an error of |w| |v|, about 1,
   against nsr's bound of 7e-5.
2. Two default-domain opset entries ("" and "ai.onnx"): nsr takes the larger, onnxruntime the last.
   The "opset >= 13" refusal is bypassed; onnxruntime runs Max-6 (no broadcasting) while nsr reads
   Max-13. Only the cross-check catches it here (a runtime error in onnxruntime); it is not refused by
   the reader.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
from click.testing import CliRunner
from conftest import write_model
from onnx import helper, numpy_helper

from certifier.cli import main
from formats.errors import FormatError
from formats.model import parse_model

ROOT = Path(__file__).resolve().parents[1]
LINEAR = ROOT / "examples" / "linear"
SUB = np.float32(2.0**-126 - 2.0**-149)  # the largest subnormal float32
C = np.float32(float(SUB) * 2.0**126)  # SUB * 2**126 = 1 - 2**-23, exact in float32
# A related pair (z = 0.7 - |q| > 0, |p - xh| = 0) and a source input: nsr's K is 0.25 there.
POINT = {"x": [[1.0, 0.0]], "x_hat": [[1.0]], "u_hat": [[0.0]]}


def _write(folder: Path, m: onnx.ModelProto) -> bytes:
    return write_model(folder, m.SerializeToString(), LINEAR)


def plant_subnormal(folder: Path) -> bytes:
    """examples/linear with K = clamp(relu(G v + 20) + SUB relu(2**126 p) - C relu(p) - 20): the two
    new terms cancel exactly (nsr, and onnxruntime with gradual underflow); under DAZ the SUB weight
    reads as 0 and K drops by C p."""
    m = onnx.load(str(LINEAR / "model.onnx"))
    g = m.graph
    get = {t.name: numpy_helper.to_array(t) for t in g.initializer}
    W0 = np.vstack([get["K/W0"], [[2.0**126, 0, 0, 0]], [[1.0, 0, 0, 0]]]).astype(np.float32)
    b0 = np.r_[get["K/b0"], [0.0, 0.0]].astype(np.float32)
    W2 = np.array([[get["K/W2"][0, 0], SUB, -C]], np.float32)
    keep = [t for t in g.initializer if t.name not in ("K/W0", "K/b0", "K/W2")]
    del g.initializer[:]
    g.initializer.extend(keep)
    g.initializer.extend(
        [numpy_helper.from_array(W0, "K/W0"), numpy_helper.from_array(b0, "K/b0"), numpy_helper.from_array(W2, "K/W2")]
    )
    return _write(folder, m)


def certify(folder: Path):
    return CliRunner().invoke(main, [str(folder / "model.onnx"), str(folder / "manifest.json"), "-q", "--workers", "1"])


_DAZ_SCRIPT = r"""
import sys, json, numpy as np, onnxruntime as ort, torch
o = ort.SessionOptions(); o.intra_op_num_threads = 1; o.log_severity_level = 3
s = ort.InferenceSession(open(sys.argv[1], "rb").read(), o, providers=["CPUExecutionProvider"])
# after the session exists: creating a session resets the calling thread's FTZ/DAZ bits
if not torch.set_flush_denormal(True):
    print("unsupported"); sys.exit(0)
feeds = {k: np.asarray(v, np.float32) for k, v in json.loads(sys.argv[2]).items()}
print(float(s.run(["K"], feeds)[0][0, 0]))
"""


def test_subnormal_weight_is_lost_by_onnxruntime_under_denormals_are_zero(tmp_path):
    """The attack: onnxruntime's K at POINT is 0.25 normally and -0.75 with DAZ set on the thread that runs
    it (here by torch.set_flush_denormal; onnxruntime's session.set_denormal_as_zero does the same on its
    pool threads, so rows split across threads are affected nondeterministically): the successor p' = 0.75, xh' = 0.95 are 0.2 > epsilon
    apart although z(p', q', xh') = 0.6 says related."""
    data = plant_subnormal(tmp_path)
    import onnxruntime as ort

    o = ort.SessionOptions()
    o.log_severity_level = 3
    s = ort.InferenceSession(data, o, providers=["CPUExecutionProvider"])
    feeds = {k: np.asarray(v, np.float32) for k, v in POINT.items()}
    assert s.run(["K"], feeds)[0][0, 0] == pytest.approx(0.25, abs=1e-6)
    # process-wide DAZ (torch.set_flush_denormal), default optimisations, one thread: deterministic
    path = tmp_path / "model.onnx"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, "-c", _DAZ_SCRIPT, str(path), json.dumps(POINT)], capture_output=True, text=True, env=env
    )
    assert out.returncode == 0, out.stderr
    if out.stdout.strip() == "unsupported":
        pytest.skip("no flush-to-zero on this CPU")
    assert float(out.stdout) == pytest.approx(-0.75, abs=1e-6)


def test_subnormal_weight_certificate_is_not_passed(tmp_path):
    """Today nsr-certify exits 0 on it, claiming K 'by any IEEE float32 evaluation' within 7.08e-05."""
    plant_subnormal(tmp_path)
    res = certify(tmp_path)
    assert res.exit_code == 3, res.output
    assert len([ln for ln in res.output.splitlines() if ln.strip()]) == 1


def test_a_subnormal_constant_is_refused():
    """What the fix should do: refuse a nonzero subnormal constant, naming the initializer (bad input)."""
    m = onnx.load(str(LINEAR / "model.onnx"))
    for t in m.graph.initializer:
        if t.name == "K/W2":
            t.CopyFrom(numpy_helper.from_array(np.array([[SUB]], np.float32), "K/W2"))
    with pytest.raises(FormatError, match="K/W2"):
        parse_model(m.SerializeToString())


# ------------------------------------------------------------------------------------ opset entries


def _two_opsets(later: int) -> onnx.ModelProto:
    m = onnx.load(str(LINEAR / "model.onnx"))
    m.opset_import.append(helper.make_opsetid("ai.onnx", later))
    return m


def test_onnxruntime_runs_the_last_default_domain_opset():
    """("", 17) then ("ai.onnx", 7): onnxruntime runs Max-6, which does not broadcast (fails on a batch
    of 2); with ("ai.onnx", 12) it loads and runs."""
    import onnxruntime as ort

    feeds = {k: np.repeat(np.asarray(v, np.float32), 2, axis=0) for k, v in POINT.items()}
    s = ort.InferenceSession(_two_opsets(7).SerializeToString(), providers=["CPUExecutionProvider"])
    with pytest.raises(Exception, match="Max"):
        s.run(["K"], feeds)
    s = ort.InferenceSession(_two_opsets(12).SerializeToString(), providers=["CPUExecutionProvider"])
    assert s.run(["K"], feeds)[0].shape == (2, 1)


@pytest.mark.parametrize("later", [7, 12])
def test_a_second_default_domain_opset_is_refused(later):
    with pytest.raises(FormatError, match="opset"):
        parse_model(_two_opsets(later).SerializeToString())
