"""The trainer's networks: ReLU MLPs for z and K, with a linear skip path, exported as exact ReLU chains.

A network here is ``out = A v + c + W_L relu(... relu(W_1 n(v) + b_1) ...)`` with ``n(v)`` an input
normalisation onto [-1, 1] (folded into W_1 on export). The skip path keeps the Lipschitz bound tight
for maps that are mostly linear, like an interface that cancels a mismatch. On export it becomes
ReLU units ``relu(v + M)`` carried through every layer with identity weights, exact wherever
``v + M > 0``, i.e. on the boxes (M is set from them), so the exported chain computes the same
function on every point the certifier evaluates and uses only Gemm, Relu and the clamp.

``lipschitz_bound`` is bound (b) of the spec on the exported chain, computed in torch so it can be
penalised; a test checks it equals the certifier's NumPy bound.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from formats.network import Affine, Clamp, Network, Relu


class Net(nn.Module):
    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        hidden: list[int],
        low: np.ndarray,
        high: np.ndarray,
        skip: bool = True,
        clamp: tuple[np.ndarray, np.ndarray] | None = None,
        inputs: tuple[str, ...] = (),
    ) -> None:
        super().__init__()
        centre = (np.asarray(low) + np.asarray(high)) / 2
        half = np.maximum((np.asarray(high) - np.asarray(low)) / 2, 1e-9)
        self.register_buffer("centre", torch.tensor(centre, dtype=torch.float64))
        self.register_buffer("inv_half", torch.tensor(1.0 / half, dtype=torch.float64))
        # The skip bias M: v + M > 0 on the boxes (with room for successor points slightly outside).
        self.skip_bias = float(np.max(np.abs(np.concatenate([low, high])))) * 2 + 1.0
        sizes = [in_dim, *hidden, out_dim]
        self.layers = nn.ModuleList(nn.Linear(a, b, dtype=torch.float64) for a, b in zip(sizes[:-1], sizes[1:]))
        with torch.no_grad():
            self.layers[-1].weight.mul_(0.1)
            self.layers[-1].bias.zero_()
        self.skip = nn.Linear(in_dim, out_dim, dtype=torch.float64) if skip else None
        if self.skip is not None:
            with torch.no_grad():
                self.skip.weight.zero_()
                self.skip.bias.zero_()
        self.has_clamp = clamp is not None
        if clamp is not None:  # buffers, so .to(device) moves them
            self.register_buffer("clamp_low", torch.tensor(np.asarray(clamp[0]), dtype=torch.float64))
            self.register_buffer("clamp_high", torch.tensor(np.asarray(clamp[1]), dtype=torch.float64))
        self.inputs = inputs

    def forward(self, v: torch.Tensor, clamp: bool = True) -> torch.Tensor:
        h = (v - self.centre) * self.inv_half
        for i, layer in enumerate(self.layers):
            h = layer(h)
            if i < len(self.layers) - 1:
                h = torch.relu(h)
        if self.skip is not None:
            h = h + self.skip(v)
        if clamp and self.has_clamp:
            h = torch.minimum(torch.maximum(h, self.clamp_low), self.clamp_high)
        return h

    def folded(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The MLP's (W, b) with the input normalisation folded into the first layer."""
        out = []
        for i, layer in enumerate(self.layers):
            W, b = layer.weight, layer.bias
            if i == 0:
                b = b - W @ (self.centre * self.inv_half)
                W = W * self.inv_half[None, :]
            out.append((W, b))
        return out

    def lipschitz_bound(self) -> torch.Tensor:
        """Bound (b), || |W_L| ... |W_1| + |A| ||_inf, of the exported chain (differentiable)."""
        mats = [W for W, _ in self.folded()]
        P = mats[0].abs()
        for W in mats[1:]:
            P = W.abs() @ P
        if self.skip is not None:
            P = P + self.skip.weight.abs()
        return P.sum(dim=1).max()

    def export(self) -> Network:
        """The exact ReLU chain (Gemm/Relu/clamp) computing this network on the boxes. With the MLP's
        output layer exactly zero (a linear guess not yet trained), the chain is the one affine layer it
        computes: the same function and bound, fewer units for the certifier to relax and round."""
        with torch.no_grad():
            mats = [(W.detach().cpu().numpy().copy(), b.detach().cpu().numpy().copy()) for W, b in self.folded()]
            d = mats[0][0].shape[1]
            M = self.skip_bias
            layers = []
            if self.skip is not None and not np.any(mats[-1][0]):
                A = self.skip.weight.detach().cpu().numpy().copy()
                c = self.skip.bias.detach().cpu().numpy().copy()
                layers.append(Affine(A, mats[-1][1] + c))
                mats = []
            n_layers = len(mats)
            for i, (W, b) in enumerate(mats):
                last = i == n_layers - 1
                if self.skip is None:
                    layers.append(Affine(W, b))
                    if not last:
                        layers.append(Relu())
                    continue
                A = self.skip.weight.detach().cpu().numpy()
                c = self.skip.bias.detach().cpu().numpy()
                if last:
                    # out = W h + b + A (s - M) + c, where s = v + M is carried alongside h
                    Wf = np.concatenate([W, A], axis=1)
                    layers.append(Affine(Wf, b + c - A @ np.full(d, M)))
                    continue
                prev = mats[i - 1][0].shape[0] if i > 0 else None
                if i == 0:
                    Wf = np.concatenate([W, np.eye(d)], axis=0)
                    bf = np.concatenate([b, np.full(d, M)])
                else:
                    Wf = np.block([[W, np.zeros((W.shape[0], d))], [np.zeros((d, prev)), np.eye(d)]])
                    bf = np.concatenate([b, np.zeros(d)])
                layers.append(Affine(Wf, bf))
                layers.append(Relu())
            if self.has_clamp:
                layers.append(Clamp(self.clamp_low.cpu().numpy().copy(), self.clamp_high.cpu().numpy().copy()))
            return Network(inputs=self.inputs, layers=tuple(layers))


class PolytopeZ(nn.Module):
    """z(v) = min_j (b_j - |g_j . v|): a polytope relation (faces G, offsets b, both trained), exported as
    an exact ReLU chain: [G; -G], then a tree of pairwise minima, min(a, c) = relu(a) - relu(-a) -
    relu(a - c) (the construction of cases/pendulum.py's reference networks, for any number of faces)."""

    def __init__(self, faces: np.ndarray, bounds: np.ndarray, inputs: tuple[str, ...] = ()) -> None:
        super().__init__()
        self.G = nn.Parameter(torch.tensor(np.asarray(faces, dtype=np.float64)))
        self.b = nn.Parameter(torch.tensor(np.asarray(bounds, dtype=np.float64)))
        self.inputs = inputs
        k = len(bounds)
        # The tree: per level the unit matrix M (units x values) and the read-out N (values' x units).
        self.tree: list[tuple[np.ndarray, np.ndarray]] = []
        while k > 1:  # one face: z = b - h+ - h- is read out of layer 1 directly
            pairs, M_rows, N_rows = k // 2, [], []
            for p in range(pairs):
                a, c = np.zeros(k), np.zeros(k)
                a[2 * p], c[2 * p + 1] = 1.0, 1.0
                M_rows += [a, -a, a - c]
            if k % 2:
                a = np.zeros(k)
                a[k - 1] = 1.0
                M_rows += [a, -a]
            units = len(M_rows)
            for p in range(pairs):
                r = np.zeros(units)
                r[3 * p : 3 * p + 3] = [1.0, -1.0, -1.0]
                N_rows.append(r)
            if k % 2:
                r = np.zeros(units)
                r[3 * pairs : 3 * pairs + 2] = [1.0, -1.0]
                N_rows.append(r)
            self.tree.append((np.array(M_rows), np.array(N_rows)))
            k = len(N_rows)

    def chain(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The exported chain's (W, b), built from the parameters (differentiable)."""
        G, b = self.G, self.b
        k = G.shape[0]
        out = [(torch.cat([G, -G], 0), torch.zeros(2 * k, dtype=G.dtype, device=G.device))]
        # values a = b - h+ - h-: affine in layer 1's units
        A = torch.cat([-torch.eye(k, dtype=G.dtype, device=G.device)] * 2, 1)
        c = b
        for M, N in self.tree:
            Mt = torch.tensor(M, dtype=G.dtype, device=G.device)
            out.append((Mt @ A, Mt @ c))
            A = torch.tensor(N, dtype=G.dtype, device=G.device)
            c = torch.zeros(N.shape[0], dtype=G.dtype, device=G.device)
        out.append((A, c.reshape(-1)))
        return out

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        return (self.b - (v @ self.G.T).abs()).min(dim=1, keepdim=True).values

    def lipschitz_bound(self) -> torch.Tensor:
        mats = [W for W, _ in self.chain()]
        P = mats[0].abs()
        for W in mats[1:]:
            P = W.abs() @ P
        return P.sum(dim=1).max()

    def export(self) -> Network:
        with torch.no_grad():
            mats = [(W.detach().cpu().numpy().copy(), b.detach().cpu().numpy().copy()) for W, b in self.chain()]
        layers = []
        for i, (W, b) in enumerate(mats):
            layers.append(Affine(W, b))
            if i < len(mats) - 1:
                layers.append(Relu())
        return Network(inputs=self.inputs, layers=tuple(layers))
