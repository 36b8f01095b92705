"""The trainer: its bound equals the certifier's, export is exact, losses aim at the checks, resume."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import cases  # noqa: E402
from certifier.bounds.lipschitz import lipschitz_bounds  # noqa: E402
from formats.model import build_model, onnxruntime_forward, parse_model  # noqa: E402
from trainer.config import load_config  # noqa: E402
from trainer.nets import Net  # noqa: E402
from trainer.train import Trainer, float32_network, train  # noqa: E402


@pytest.mark.parametrize("skip", [True, False])
@pytest.mark.parametrize("hidden", [[8], [16, 16], [20] * 5])
def test_torch_bound_equals_the_certifiers_numpy_bound(skip, hidden):
    rng = np.random.default_rng(len(hidden))
    lo, hi = rng.uniform(-2, 0, 4), rng.uniform(0.1, 2, 4)
    torch.manual_seed(0)
    net = Net(4, 2, hidden, lo, hi, skip=skip, clamp=(-np.ones(2), np.ones(2)), inputs=("x", "x_hat", "u_hat"))
    with torch.no_grad():
        for p in net.parameters():
            p.normal_()
    ours = float(net.lipschitz_bound().detach())
    theirs = lipschitz_bounds(net.export()).abs_product
    assert ours == pytest.approx(theirs, rel=1e-8)
    assert theirs >= ours  # the certifier rounds upward


def test_export_is_exact_and_onnxruntime_agrees():
    pair = cases.load("demo")
    tr = Trainer(load_config("demo", None, "default", {}), pair)
    with torch.no_grad():
        for p in list(tr.k.parameters()) + list(tr.z.parameters()):
            p.normal_(0, 0.3)
    rng = np.random.default_rng(0)
    x = pair.target.states.sample(rng, 300)
    xh = pair.source.states.sample(rng, 300)
    uh = pair.source.inputs.sample(rng, 300)
    vk = np.concatenate([x, xh, uh], 1)
    kt = tr.k(torch.tensor(vk)).detach().numpy()
    z, k = tr.z.export(), tr.k.export()
    np.testing.assert_allclose(k.forward(vk), kt, atol=1e-12)
    data = build_model(float32_network(z), float32_network(k), (2, 1, 1)).SerializeToString()
    z2, k2, _, _ = parse_model(data)
    zo, ko = onnxruntime_forward(data, x, xh, uh)
    assert np.max(np.abs(k2.forward(vk) - ko)) < 1e-5
    assert np.max(np.abs(z2.forward(vk[:, :3]) - zo)) < 1e-5
    assert np.max(np.abs(k2.forward(vk) - kt)) < 1e-5  # float32 rounding only


def _losses(tr):
    with torch.no_grad():
        return {k: float(v) for k, v in tr.losses().items()}


def _linear_trainer():
    return Trainer(load_config("linear", None, "default", {}), cases.load("linear"))


def _set_exact_interface(tr):
    """K = the hand-written linear interface (through the skip path), MLP output zeroed."""
    with torch.no_grad():
        tr.k.skip.weight.copy_(torch.tensor([[-4.5, -2.5, 4.75, 0.5]]))
        tr.k.skip.bias.zero_()
        tr.k.layers[-1].weight.zero_()
        tr.k.layers[-1].bias.zero_()


def test_output_loss_vanishes_for_the_exact_interface_and_grows_with_a_wrong_gain():
    tr = _linear_trainer()
    _set_exact_interface(tr)
    good = _losses(tr)
    with torch.no_grad():
        tr.k.skip.weight.mul_(0.5)
    bad = _losses(tr)
    assert bad["c"] > good["c"] and bad["match"] > 10 * good["match"]


def test_lipschitz_bound_costs_in_the_output_hinge():
    """With the exact interface, inflating L_K (without changing K on the grid much) raises the
    output loss: the radii are computed from the torch bound, as the certifier computes them."""
    tr = _linear_trainer()
    _set_exact_interface(tr)
    base = _losses(tr)["c"]
    with torch.no_grad():  # a dead unit with huge weights: same K on the boxes, much larger bound
        tr.k.layers[0].weight[0].fill_(1000.0)
        tr.k.layers[0].bias[0] = -1e7
        tr.k.layers[-1].weight[0, 0] = 1.0
    inflated = _losses(tr)
    assert inflated["LK"] > 100 and inflated["c"] > base


def test_in_and_out_hinges_follow_the_one_step_error():
    tr = _linear_trainer()
    _set_exact_interface(tr)
    L = _losses(tr)
    # Where |q| is large K clamps, the one-step error exceeds eps - gamma, and z (initially +1
    # everywhere) is pushed below the out threshold; elsewhere z is already above the margin.
    assert L["out"] > 0.0 and L["in"] == 0.0
    with torch.no_grad():
        tr.z.layers[-1].bias.fill_(-5.0)
    L = _losses(tr)
    assert L["in"] > 1.0 and L["out"] == 0.0


@pytest.mark.slow  # default tier under 5 minutes on a slow day; CI runs the slow tier too
def test_resume_continues_where_it_stopped(tmp_path):
    cfg = load_config("linear", None, "default", {"max_rounds": 1, "round_every": 20})
    pair = cases.load("linear")
    ck = tmp_path / "checkpoint.pt"
    first = train(cfg, pair, checkpoint=ck)
    assert ck.is_file() and first.iteration == 20
    again = train(cfg, pair, resume=ck, checkpoint=ck)
    assert again.iteration == 40 and len(again.history) == 2


@pytest.mark.slow  # end to end, minutes: the second tier
def test_demo_trains_to_a_certificate_nsr_certify_accepts(tmp_path):
    """The issue's end-to-end: nsr-train --out DIR, then nsr-certify DIR/model.onnx DIR/manifest.json."""
    from click.testing import CliRunner

    from certifier.cli import main as certify
    from trainer.cli import main as train_cli

    # The budget now bounds the whole run, checks included: room for a loaded 2-core machine (it stops at
    # the first in-process PASS, in well under a minute unloaded).
    res = CliRunner().invoke(train_cli, ["--out", str(tmp_path), "--seed", "0", "--max-minutes", "10"])
    assert res.exit_code == 0, res.output
    out = CliRunner().invoke(certify, [str(tmp_path / "model.onnx"), str(tmp_path / "manifest.json")])
    assert out.exit_code == 0, out.output
    assert "verdict: PASS" in out.output


@pytest.mark.slow  # default tier under 5 minutes on a slow day; CI runs the slow tier too
def test_adaptive_training_writes_the_minimum_steps_and_weights(tmp_path):
    """nsr-train --min-state-step/--min-input-step: the rounds use the certifier's adaptive engine, the
    manifest gets grid.min_* and measured split weights, and nsr-certify (adaptive) accepts it."""
    import json

    from click.testing import CliRunner

    from certifier.cli import main as certify
    from trainer.cli import main as train_cli

    args = ["--out", str(tmp_path), "--seed", "0", "--max-minutes", "5", "--state-step", "0.02", "--input-step", "0.02"]
    res = CliRunner().invoke(train_cli, [*args, "--min-state-step", "0.01", "--min-input-step", "0.01"])
    assert res.exit_code == 0, res.output
    grid = json.loads((tmp_path / "manifest.json").read_text())["grid"]
    assert grid["min_state_step"] == 0.01 and grid["min_input_step"] == 0.01
    assert len(grid["split_weights"]) == 4 and all(w > 0 for w in grid["split_weights"])
    out = CliRunner().invoke(certify, [str(tmp_path / "model.onnx"), str(tmp_path / "manifest.json")])
    assert out.exit_code == 0 and "refinement:" in out.output, out.output


def test_bad_case_and_bad_config(tmp_path):
    from click.testing import CliRunner

    from trainer.cli import main as train_cli

    res = CliRunner().invoke(train_cli, ["nope", "--out", str(tmp_path)])
    assert res.exit_code == 3 and "unknown case 'nope'" in res.output
    cfg = tmp_path / "t.toml"
    cfg.write_text("state_step = 'fine'\n")
    res = CliRunner().invoke(train_cli, ["demo", "--out", str(tmp_path), "--config", str(cfg)])
    assert res.exit_code == 3 and "t.toml: state_step must be a number" in res.output
    cfg.write_text("no_such_setting = 1\n")
    res = CliRunner().invoke(train_cli, ["demo", "--out", str(tmp_path), "--config", str(cfg)])
    assert res.exit_code == 3 and "no_such_setting is not a training setting" in res.output


def test_paper_preset_has_the_papers_architectures_and_exports_exactly():
    cfg = load_config("linear", None, "paper", {})
    assert cfg.z_hidden == [20] * 5 and cfg.k_hidden == [200] * 5 and cfg.period == 500
    tr = Trainer(cfg, cases.load("linear"))
    tr.train_steps(3)
    rng = np.random.default_rng(0)
    v = np.concatenate(
        [
            cases.load("linear").target.states.sample(rng, 50),
            rng.uniform(-1, 1, (50, 1)),
            rng.uniform(-0.5, 0.5, (50, 1)),
        ],
        1,
    )
    np.testing.assert_allclose(tr.k.export().forward(v), tr.k(torch.tensor(v)).detach().numpy(), atol=1e-10)
    assert len([layer for layer in tr.k.export().affine_layers()]) == 6


def test_same_seed_same_model():
    """--seed makes a run reproducible: the same exported weights, bit for bit. (Coarse steps: the
    round's in-process check is not what is compared, and a coarse one is quick.)"""
    quick = {"max_rounds": 1, "round_every": 30, "state_step": 0.05, "input_step": 0.05, "initial_step": 0.05}
    cfg = load_config("linear", None, "default", quick)
    pair = cases.load("linear")
    a, b = train(cfg, pair), train(cfg, pair)
    for la, lb in zip(
        a.k.export().affine_layers() + a.z.export().affine_layers(),
        b.k.export().affine_layers() + b.z.export().affine_layers(),
    ):
        np.testing.assert_array_equal(la.W, lb.W)
        np.testing.assert_array_equal(la.b, lb.b)
    c = train(load_config("linear", None, "default", {**quick, "seed": 1}), pair)
    assert not np.array_equal(a.k.export().affine_layers()[0].W, c.k.export().affine_layers()[0].W)


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_device_cuda_without_cuda_is_a_usage_error(tmp_path):
    from click.testing import CliRunner

    from trainer.cli import main as train_cli

    res = CliRunner().invoke(train_cli, ["linear", "--out", str(tmp_path), "--device", "cuda"])
    assert res.exit_code == 2 and "torch sees no CUDA device" in res.output
