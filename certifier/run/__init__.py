"""Running a certification: the checks in fail-fast order (``engine``), C3's blocks in this process, a
local pool or a Dask cluster (``backends``), resumable runs (``checkpoint``), and onnxruntime against
nsr's reading of the graph (``crosscheck``). Decides nothing itself: verdicts come from ``certifier.checks``."""
