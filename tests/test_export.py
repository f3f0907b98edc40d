"""The PyTorch twin (cotdrive_jax/export/): output parity with the JAX forecaster for every
ensemble size and ablation switch, loss and gradient parity, the converter's key checks,
and the export CLI end to end (files, reload with torch alone, test metrics).

Parity is fp32 with |torch - jax| <= 1e-5 + 1e-6 |jax|: the relative term matters only for
the means (tens of metres after the constant-velocity anchor, where one float32 ulp is
already ~4e-6); probabilities and sigmas are O(1) and held to 1e-5 absolute.
The JAX side runs random parameters (no initialiser compiled) through a forward compiled at
XLA's backend optimisation level 0 (several times faster to compile here; the export CLI
test checks the default compile), so the whole file stays within about half a minute.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from flax import nnx  # noqa: E402

from cotdrive_jax.export import convert, torch_loss  # noqa: E402
from cotdrive_jax.export import torch_model as tm  # noqa: E402
from cotdrive_jax.model import ENSEMBLES, Forecaster, config  # noqa: E402
from tests.model_fixtures import make_batch, tiny_config  # noqa: E402

ATOL, RTOL = 1e-5, 1e-6
FAST = {"xla_backend_optimization_level": 0}
URBAN = {"hist_steps": 6, "fut_steps": 6, "num_agents": 4}  # 2 Hz shapes, tiny

# Every switch of model/config.py takes each of its values at least once.
# (The paper's default, ensemble 3x2 with every part on, is test_training_parity_3x2's.)
CASES = {
    "0-noLI-zero-anchor": {"ensemble": "0", "use_language": False, "anchor": "zero"},
    "1-noIA-cross-mlp": {"ensemble": "1", "use_interaction": False, "cross": "mlp"},
    "2-decoder-mlp-urban": {"ensemble": "2", "decoder": "mlp", **URBAN},
    "3-urban-lon2-noLI-cross-mlp": {"ensemble": "3", "num_lon": 2, "use_language": False,
                                    "cross": "mlp", "mslstm_scales": (1, 2, 4),
                                    "tcn_kernel": 2, "tcn_dilations": (1, 2, 4), **URBAN},
    "3x3-anchor1": {"ensemble": "3x3", "anchor_steps": 1, "cls_heads": 1, "heads": 1},
}


def random_params(cfg, seed=0):
    """(graphdef, params) of Forecaster(cfg) with random values (fan-in scaled)."""
    graphdef, state = nnx.split(nnx.eval_shape(lambda: Forecaster(cfg, rngs=nnx.Rngs(0))))
    rng = np.random.default_rng(seed)

    def draw(s):
        scale = 1.0 / np.sqrt(s.shape[-2]) if len(s.shape) >= 2 else 0.3
        return (rng.uniform(-1.5, 1.5, s.shape) * scale).astype(np.float32)

    return graphdef, jax.tree.map(draw, state)


def hard_batch(cfg, b=7, seed=0):
    """make_batch plus the awkward cases: an agent that is all padding holding NaN, a frame
    where no agent exists (every attention key masked), a target seen only at t0 (no
    velocity for the anchor), a NaN text row marked valid, a window without text, a text
    row of tiny variance (where the LayerNorm epsilon shows) and, with b > 6, a target
    that is all padding (every key of the cross-modal and classifier attention masked)."""
    batch = make_batch(cfg, b=b, seed=seed)
    hist, hv = batch["hist"], batch["hist_valid"]
    hv[1, -1] = False
    hist[1, -1] = np.nan
    hv[2, :, 0] = False
    hist[2, :, 0] = np.nan
    hv[3, 0, :-1] = False
    hist[3, 0, :-1] = 1e6  # garbage where masked
    if b > 6:
        hv[6, 0] = False
        hist[6, 0] = np.nan
    batch["lane_valid"] &= hv
    batch["agent_valid"] = hv[:, :, -1]
    batch["text_feat"][4] = np.nan
    batch["text_feat"][0] *= 1e-3
    return batch


def run_jax(graphdef, params, batch):
    fn = jax.jit(lambda p, b: nnx.merge(graphdef, p)(b)).lower(params, batch).compile(FAST)
    return jax.device_get(fn(params, batch))


def to_torch(batch):
    return {k: torch.from_numpy(np.array(v)) for k, v in batch.items()}


def assert_close(jax_out, torch_out):
    assert set(jax_out) == set(torch_out)
    for k, ref in jax_out.items():
        got = torch_out[k].detach().numpy()
        assert got.shape == ref.shape, k
        assert np.isfinite(got).all(), k
        np.testing.assert_allclose(got, ref, atol=ATOL, rtol=RTOL, err_msg=k)


@pytest.mark.parametrize("case", list(CASES))
def test_forward_parity(case):
    cfg = tiny_config(**CASES[case])
    graphdef, params = random_params(cfg)
    batch = hard_batch(cfg)
    jax_out = run_jax(graphdef, params, batch)
    model = convert.build_torch_model(params, cfg)
    with torch.no_grad():
        out = model(to_torch(batch))
    assert_close(jax_out, out)
    # The outputs are not degenerate: modes differ, probabilities are not uniform.
    assert out["traj"].shape[1] == config.num_modes(cfg)
    if out["traj"].shape[1] > 1:
        assert out["traj"][:, 0].sub(out["traj"][:, 1]).abs().max() > 1e-3
        assert out["mode_log_prob"].std(-1).min() > 1e-4


def test_bf16_runs_under_autocast():
    """dtype=bfloat16: bf16 matmuls (CPU autocast), float32 outputs near the fp32 twin's."""
    cfg = tiny_config(ensemble="3")
    _, params = random_params(cfg)
    batch = to_torch(hard_batch(cfg))
    with torch.no_grad():
        ref = convert.build_torch_model(params, cfg)(batch)
        out = convert.build_torch_model(params, tiny_config(ensemble="3", dtype="bfloat16"))(batch)
    for k, v in ref.items():
        assert out[k].dtype == torch.float32, k
        np.testing.assert_allclose(out[k].numpy(), v.numpy(), atol=0.1, rtol=0.02, err_msg=k)
    assert (out["traj"] - ref["traj"]).abs().max() > 1e-4  # bf16 really ran


def test_training_parity_3x2():
    """The paper's default (ensemble 3x2, every part on): forward outputs, torch_loss =
    losses.stage2_loss, and torch's gradients = the JAX gradients pushed through the same
    key table (so the bench trains the two on the same objective)."""
    from cotdrive_jax.losses import stage2_loss

    cfg = tiny_config()
    graphdef, params = random_params(cfg, seed=1)
    batch = hard_batch(cfg, b=6, seed=1)
    rng = np.random.default_rng(1)
    batch["fut"] = rng.normal(size=(6, cfg.fut_steps, 2)).astype(np.float32)
    batch["fut_valid"] = rng.random((6, cfg.fut_steps)) > 0.3
    batch["fut_valid"][5] = False  # a window with no valid future step
    batch["lat"] = rng.integers(0, 3, 6)
    batch["lon"] = rng.integers(0, 3, 6)

    def loss_fn(p, b):
        out = nnx.merge(graphdef, p)(b)
        loss, metrics = stage2_loss(outputs=out, batch=b, alpha=0.5, num_lon=3)
        return loss, (metrics, out)

    fn = jax.jit(jax.value_and_grad(loss_fn, has_aux=True)).lower(params, batch).compile(FAST)
    (_, (metrics, jax_out)), grads = jax.device_get(fn(params, batch))
    model = convert.build_torch_model(params, cfg)
    tb = to_torch(batch)
    out = model(tb)
    assert_close(jax_out, out)
    loss, tmetrics = torch_loss(outputs=out, batch=tb, alpha=0.5, num_lon=3)
    loss.backward()
    assert set(tmetrics) == set(metrics)
    for k, v in metrics.items():
        np.testing.assert_allclose(tmetrics[k].item(), float(v), rtol=1e-5, atol=1e-5,
                                   err_msg=k)
    want = convert.torch_state_dict(grads, cfg)
    for name, p in model.named_parameters():
        if not p.requires_grad:  # the LSTMs' frozen zero bias_hh
            assert name.endswith("bias_hh_l0") and p.grad is None and not p.any()
            continue
        g = want[name].numpy()
        np.testing.assert_allclose(p.grad.numpy(), g, rtol=1e-4,
                                   atol=1e-6 + 1e-5 * np.abs(g).max(), err_msg=name)


def test_config_helpers_match_the_jax_config():
    for spec in ENSEMBLES:
        for decoder in ("ensemble", "mlp"):
            cfg = tiny_config(ensemble=spec, decoder=decoder)
            plain = tm.plain_config(cfg)
            assert tm.parse_ensemble(spec) == config.parse_ensemble(spec)
            assert tm.num_members(plain) == config.num_members(cfg)
            assert tm.num_modes(plain) == config.num_modes(cfg)
    from cotdrive_jax.model.decoder import mode_onehots
    from cotdrive_jax.model.inputs import input_dim

    assert tm.input_dim(tm.plain_config(tiny_config())) == input_dim(tiny_config())
    np.testing.assert_array_equal(tm.mode_onehots(3, 2).numpy(), np.asarray(mode_onehots(3, 2)))
    with pytest.raises(ValueError, match="ensemble='4'"):
        tm.TorchForecaster(tiny_config(ensemble="4"))
    with pytest.raises(ValueError, match="cross='conv'"):
        tm.TorchForecaster(tiny_config(cross="conv"))


def test_layer_norms_use_flax_epsilon():
    eps = nnx.LayerNorm(4, rngs=nnx.Rngs(0)).epsilon
    model = tm.TorchForecaster(tiny_config())
    norms = [m for m in model.modules() if isinstance(m, torch.nn.LayerNorm)]
    assert len(norms) == 4 and all(m.eps == eps for m in norms)  # text, 1 layer x 2, cross
    from cotdrive_jax.export.torch_layers import LN_EPS

    assert LN_EPS == eps  # (the ensemble's per-member norms)


def test_torch_init_follows_the_jax_scheme():
    """A twin built without JAX weights starts like the JAX model: zero biases except the
    forget gates, unit norms, fan-in-scaled weights; the hh biases stay frozen at 0."""
    model = tm.TorchForecaster(tiny_config())
    lstm = model.language.lstm
    n = lstm.hidden_size
    assert not lstm.bias_hh_l0.requires_grad and not lstm.bias_hh_l0.any()
    np.testing.assert_array_equal(lstm.bias_ih_l0[n:2 * n].detach().numpy(), 1.0)
    assert not lstm.bias_ih_l0[:n].any()
    assert (model.cross.norm.weight == 1).all()
    w = model.interaction.embed.layers[0].weight
    bound = np.sqrt(3.0 / w.shape[1])
    assert w.abs().max() <= bound and w.abs().max() > 0.8 * bound


# ------------------------------------------------------------------------ converter checks
def _flat_params(cfg):
    _, params = random_params(cfg)
    return convert.flatten_params(params)


def test_key_table_uses_every_leaf_once_and_sets_every_key():
    cfg = tiny_config()
    flat = _flat_params(cfg)
    module = tm.TorchForecaster(cfg)
    state = convert.torch_state_dict(flat, cfg)  # a flat {"a/b": array} works too
    assert set(state) == set(module.state_dict())
    assert sum(v.numel() for k, v in state.items() if "bias_hh" not in k) == \
        sum(v.size for v in flat.values())
    # A full training config is accepted as well (its .model is used).
    assert set(convert.torch_state_dict(flat, {"model": cfg})) == set(state)


def test_missing_extra_and_misshapen_params_are_named():
    cfg = tiny_config()
    flat = _flat_params(cfg)
    broken = dict(flat)
    del broken["cross/wq/kernel"]
    with pytest.raises(KeyError, match="cross/wq/kernel.*cross.wq.weight"):
        convert.torch_state_dict(broken, cfg)
    extra = dict(flat, **{"decoder/extra": np.zeros(3, np.float32)})
    with pytest.raises(ValueError, match="does not use.*decoder/extra"):
        convert.torch_state_dict(extra, cfg)
    bad = dict(flat, **{"language/embed/kernel": np.zeros((5, 16), np.float32)})
    with pytest.raises(ValueError, match=r"language/embed/kernel.*\(5, 16\).*language.embed"):
        convert.torch_state_dict(bad, cfg)
    # Params of another ensemble: a missing architecture, too few or too many members.
    with pytest.raises(KeyError, match="maneuver/attn"):
        convert.torch_state_dict(_flat_params(tiny_config(ensemble="2")),
                                 tiny_config(ensemble="3"))
    with pytest.raises(ValueError, match="fewer members.*another ensemble"):
        convert.torch_state_dict(_flat_params(tiny_config(ensemble="3")), cfg)
    with pytest.raises(ValueError, match=r"\(3, 16, 8\).*module expects \(2, 16, 8\)"):
        convert.torch_state_dict(_flat_params(tiny_config(ensemble="3x3")), cfg)


# ----------------------------------------------------------------------------- the CLI
@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """A training workdir (config.json + best/ checkpoint of random parameters) on small
    generated windows, as cotdrive_jax.train leaves it, without training."""
    from cotdrive_jax import train
    from cotdrive_jax.data import forecast_inputs
    from cotdrive_jax.training.checkpoints import RunCheckpoints
    from tests.train_fixtures import TEXT_DIM, make_data
    from tests.train_fixtures import tiny_config as train_config

    root = tmp_path_factory.mktemp("export")
    data = make_data(root / "data")
    c = train_config(data)  # configs/sumo_highway.py:tiny (ensemble "1")
    c = train.resolve_config(c, forecast_inputs.task_of(data / "windows"), TEXT_DIM)
    work = root / "work"
    work.mkdir()
    train.save_config(c, work)
    graphdef, params = random_params(c.model, seed=2)
    ckpts = RunCheckpoints(work)
    ckpts.save_best(7, {"params": jax.tree.map(jax.numpy.asarray, params), "rest": {}},
                    {"step": 7, "val": {}})
    ckpts.close()
    return work, c, graphdef, params


def test_cli_writes_a_verified_export(workdir, tmp_path, capsys, monkeypatch):
    from cotdrive_jax.export import workdir as export_lib
    from cotdrive_jax.export.__main__ import main

    work, c, graphdef, params = workdir
    out = tmp_path / "exp"
    main(["--workdir", str(work), "--out", str(out), "--windows", "1000"])
    printed = capsys.readouterr().out
    assert "best checkpoint, step 7" in printed and "traj" in printed
    names = {p.name for p in out.iterdir()}
    assert {"model.pt", "model.safetensors", "config.json", "torch_model.py",
            "torch_layers.py", "torch_ensemble.py", "README.md", "verify.json"} <= names
    meta = json.loads((out / "config.json").read_text())
    assert meta["model"] == convert.config_json(c) and meta["source"]["step"] == 7
    report = json.loads((out / "verify.json").read_text())
    assert "12 windows of the test split" in report["windows"]
    assert all(r["excess"] <= 0 for r in report["outputs"].values())
    # The exported model's test metrics equal the JAX model's (same windows, same code).
    mj, mt = report["metrics"]["jax"], report["metrics"]["torch"]
    assert mj.keys() == mt.keys() and {"rmse_1s", "rmse_avg", "ade", "fde"} <= set(mj)
    assert any(k.startswith("minade_") for k in mj)
    for k in mj:
        assert mt[k] == pytest.approx(mj[k], rel=1e-5, abs=1e-6), k
    # safetensors and model.pt hold the same tensors.
    from safetensors.torch import load_file

    a, b = torch.load(out / "model.pt", weights_only=True), load_file(out / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # Rerunning replaces the earlier export (the same windows: nothing to compile again).
    (out / "verify.json").unlink()
    main(["--workdir", str(work), "--out", str(out), "--windows", "1000"])
    assert json.loads((out / "verify.json").read_text()) == report
    _reload_with_torch_alone(out, c, params, tmp_path)
    # A twin that computes something else is refused before anything is written.
    real = convert.torch_state_dict

    def off_by_a_little(p, cfg):
        state = real(p, cfg)
        state["decoder.head.layers.1.bias"] += 1e-3
        return state

    monkeypatch.setattr(export_lib.convert, "torch_state_dict", off_by_a_little)
    with pytest.raises(SystemExit):
        main(["--workdir", str(work), "--out", str(tmp_path / "bad"), "--windows", "1000"])
    assert "differs from the JAX model" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


LOADER = textwrap.dedent("""
    import json, sys
    for name in ("jax", "jaxlib", "flax", "cotdrive_jax", "ml_collections"):
        sys.modules[name] = None  # importing any of them now fails
    folder, batch_path, out_path = sys.argv[1:]
    sys.path.insert(0, folder)
    import torch
    from torch_model import TorchForecaster
    model = TorchForecaster(json.load(open(folder + "/config.json"))["model"])
    model.load_state_dict(torch.load(folder + "/model.pt", weights_only=True))
    model.eval()
    batch = torch.load(batch_path, weights_only=True)
    with torch.no_grad():
        out = model(batch)
        again = TorchForecaster.from_export(folder)(batch)
    assert all(torch.equal(out[k], again[k]) for k in out)
    torch.save(out, out_path)
""")


def _reload_with_torch_alone(out, c, params, tmp_path):
    """A subprocess without JAX or this package loads the export and computes exactly what
    the converted twin computes here (which verify.json compared with the JAX model)."""
    batch = hard_batch(c.model, b=5, seed=3)
    torch.save(to_torch(batch), tmp_path / "batch.pt")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    subprocess.run([sys.executable, "-c", LOADER, str(out), str(tmp_path / "batch.pt"),
                    str(tmp_path / "out.pt")], check=True, env=env, cwd=tmp_path, timeout=120)
    got = torch.load(tmp_path / "out.pt", weights_only=True)
    with torch.no_grad():
        want = convert.build_torch_model(params, c)(to_torch(batch))
    assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in want)


def test_parity_gate_counts_a_one_sided_nan():
    from cotdrive_jax.export.workdir import compare

    ref = {"traj": np.array([1.0, np.nan, 3.0], np.float32)}
    same = compare(ref, {"traj": torch.tensor([1.0, float("nan"), 3.0])})["traj"]
    assert same["excess"] <= 0
    for other in ([1.0, 2.0, 3.0], [1.0, float("nan"), float("nan")]):
        row = compare(ref, {"traj": torch.tensor(other)})["traj"]
        assert row["excess"] > 0, other


def test_cli_never_replaces_another_output_of_the_package(workdir, tmp_path, capsys):
    from cotdrive_jax.export.__main__ import main
    from cotdrive_jax.io_utils import atomic_dir

    work, _, _, _ = workdir
    other = tmp_path / "windows"
    with atomic_dir(other) as tmp:  # what prepare / build_dataset write: the same marker
        (tmp / "meta.json").write_text("{}")
    with pytest.raises(SystemExit) as e:
        main(["--workdir", str(work), "--out", str(other)])
    assert e.value.code == 2 and "not an export of this package" in capsys.readouterr().err
    assert (other / "meta.json").read_text() == "{}"


def test_cli_needs_a_checkpoint(workdir, tmp_path, capsys):
    from cotdrive_jax.export.__main__ import main

    work, c, _, _ = workdir
    empty = tmp_path / "untrained"
    empty.mkdir()
    (empty / "config.json").write_text((work / "config.json").read_text())
    with pytest.raises(SystemExit) as e:
        main(["--workdir", str(empty), "--out", str(tmp_path / "o")])
    assert e.value.code == 2
    assert "no checkpoint" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--workdir", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")])
    assert "config.json not found" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
