"""Bounds on the networks and the dynamics over a cell, rigorous in float64: Lipschitz constants
(``lipschitz``), interval and linear relaxations (``relaxation``), affine forms (``affine``) and the closed
loop's successor sets through them (``successors``), float32 deployment rounding (``rounding``), and the
row-wise reductions they share (``rows``). Nothing here knows about covers, blocks or verdicts."""
