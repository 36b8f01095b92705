"""Build examples/demo-adaptive: the shipped demo networks (examples/demo) certified at epsilon = 0.02
with adaptive cells. No training: the same model.onnx, a manifest with root steps 0.02, minimum steps
0.0025 and split weights measured by ``certifier.cover.refine.measure_split_weights`` (as nsr-train does).

With the closed-loop successor bounds (``--bounds closed-loop``, the default) the root cells pass without
a split (192,000 evaluations, about 10 s on 2 cores; ``.ci/run`` gates it); the lower bound levels need
splitting (README "Figures"); the uniform root grid (``--refine off``) fails, and the uniform grid at the
minimum step passes only with 467 M pairs, above the default --max-pairs.

python examples/build_demo_adaptive.py [OUT_DIR]
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

from certifier.problem import write_split_weights
from formats.files import write_json_atomic
from formats.versions import MANIFEST_VERSION

HERE = Path(__file__).resolve().parent
EPSILON = 0.02
ROOT_STEP = 0.02
MIN_STEP = 0.0025


def build(out_dir: str | Path) -> tuple[Path, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    src = HERE / "demo"
    doc = json.loads((src / "manifest.json").read_text())
    doc["format_version"] = MANIFEST_VERSION
    doc["epsilon"] = EPSILON
    doc["grid"].update(state_step=ROOT_STEP, input_step=ROOT_STEP, min_state_step=MIN_STEP, min_input_step=MIN_STEP)
    doc["grid"].pop("split_weights", None)
    case = doc["pair"]["case"]
    if case.endswith(".py") or ".py:" in case:  # keep a path reference pointing at the same file
        raise SystemExit("examples/demo names a built-in case; a path would need rebasing")
    doc["provenance"] = {**doc.get("provenance", {}), "built_by": "examples/build_demo_adaptive.py"}
    model = out / "model.onnx"
    if model.resolve() != (src / "model.onnx").resolve():
        shutil.copyfile(src / "model.onnx", model)
    manifest = out / "manifest.json"
    write_json_atomic(manifest, doc)
    write_split_weights(model, manifest)
    return model, manifest


if __name__ == "__main__":
    for path in build(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE / "demo-adaptive"):
        print(path)
