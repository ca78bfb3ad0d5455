"""ONNX export of a run's actors: onnxruntime against a hand-written forward pass, metadata,
shared parameters, the CLI, and errors."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from flockrl.algos import make_learner
from flockrl.cli import main
from flockrl.export import export_onnx, export_run
from flockrl.train import load_run_config, resolve_config, train

onnx = pytest.importorskip("onnx")  # in the test extras, via [export]
ort = pytest.importorskip("onnxruntime")


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("run")
    cfg, env = resolve_config(None, {"episodes": 8, "num_envs": 4, "batch_size": 16, "buffer_size": 500,
                                     "learning_starts": 40, "train_every": 10, "progress": False,
                                     "tensorboard": False, "num_units": 16},
                              {"n_agents": 3, "n_obstacles": 2, "max_steps": 10})
    train(cfg, env, path)
    return path


def _by_hand(actor: torch.nn.Module, obs: torch.Tensor, one_hot: bool) -> np.ndarray:
    """Each agent's actor, layer by layer, from the stacked weights: obs (B, N, O) -> (B, N, A)."""
    b, n, _ = obs.shape
    out = []
    for i in range(n):
        x = obs[:, i]
        if one_hot:
            x = torch.cat([x, torch.eye(n)[i].expand(b, n)], dim=1)
        s = 0 if one_hot else i
        for k, layer in enumerate(actor.layers):
            x = x @ layer.weight[s] + layer.bias[s, 0]
            x = torch.relu(x) if k < len(actor.layers) - 1 else torch.tanh(x)
        out.append(x)
    return torch.stack(out, dim=1).detach().numpy()


def _run(path: Path, obs: np.ndarray) -> np.ndarray:
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"obs": obs})[0]


def test_exported_run_matches_the_actors_by_hand_and_carries_its_contract(tiny_run: Path) -> None:
    out = tiny_run / "exported" / "policy.onnx"
    res = export_run(tiny_run, out)
    assert res["input"] == ["batch", 3, 14] and res["output"] == ["batch", 3, 2]
    assert res["trained"]["episodes"] == 8 and res["verified_max_abs_diff"] <= 1e-4
    from flockrl.evaluate import load_learner

    learner = load_learner(tiny_run)[0]
    for batch in (1, 5, 300):  # the batch axis is dynamic
        obs = torch.randn(batch, 3, 14) * 3
        np.testing.assert_allclose(_run(out, obs.numpy()), _by_hand(learner.actor, obs, False),
                                   atol=1e-5)
    meta = {p.key: p.value for p in onnx.load(out).metadata_props}
    assert meta["flockrl.n_agents"] == "3" and meta["flockrl.obs_dim"] == "14"
    assert meta["flockrl.algo"] == "matd3" and meta["flockrl.env"] == "flockrl.envs.flocking:FlockingEnv"
    _, env_cfg = load_run_config(tiny_run)
    assert json.loads(meta["flockrl.env_config"])["n_obstacles"] == env_cfg.n_obstacles == 2
    assert json.loads(meta["flockrl.trained"])["episodes"] == 8


def test_shared_parameters_export_with_the_one_hot_id() -> None:
    torch.manual_seed(0)
    learner = make_learner("maddpg", 4, 6, 2, "cpu", share_params=True, num_units=8)
    obs = torch.randn(50, 4, 6)
    path = Path(pytest.importorskip("tempfile").mkdtemp()) / "shared.onnx"
    diff = export_onnx(learner, path, obs)
    assert diff <= 1e-5
    np.testing.assert_allclose(_run(path, obs.numpy()), _by_hand(learner.actor, obs, True), atol=1e-5)


def test_one_checking_row_still_exports_a_free_batch_axis(tmp_path: Path) -> None:
    """Traced on a batch of one, the exporter would fix the batch at 1; the model must take any
    batch however few rows the check is given, and an empty check or a name not ending in
    .onnx is refused before anything is written."""
    torch.manual_seed(1)
    learner = make_learner("matd3", 3, 14, 2, "cpu", num_units=8)
    path = tmp_path / "one.onnx"
    export_onnx(learner, path, torch.randn(1, 3, 14))
    obs = torch.randn(5, 3, 14)
    np.testing.assert_allclose(_run(path, obs.numpy()), _by_hand(learner.actor, obs, False), atol=1e-5)
    with pytest.raises(ValueError, match="M >= 1"):
        export_onnx(learner, tmp_path / "none.onnx", torch.randn(0, 3, 14))
    with pytest.raises(ValueError, match="ending in .onnx"):
        export_onnx(learner, tmp_path / "policy.txt", obs)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["one.onnx"]


def test_cli_writes_policy_onnx_into_the_run_folder(tiny_run: Path, capsys: pytest.CaptureFixture[str]
                                                   ) -> None:
    assert main(["export", str(tiny_run)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["onnx"] == str(tiny_run / "policy.onnx") and (tiny_run / "policy.onnx").is_file()


def test_errors_name_the_problem(tiny_run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    learner = make_learner("matd3", 3, 20, 2, "cpu", num_units=16)
    with pytest.raises(ValueError, match=r"check_obs: expected shape \(M, 3, 20\)"):
        export_onnx(learner, tmp_path / "x.onnx", torch.zeros(4, 3, 19))
    assert main(["export", str(tmp_path / "nothing")]) == 2
    assert "config.yaml" in capsys.readouterr().err
    import flockrl.export as ex

    with monkeypatch.context() as m:  # an export that does not reproduce the learner is not written
        m.setattr(ex, "TOLERANCE", -1.0)
        with pytest.raises(ValueError, match="differ from the learner's"):
            export_onnx(learner, tmp_path / "x.onnx", torch.zeros(4, 3, 20))
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # as if the extra were not installed
    with pytest.raises(ValueError, match=r"\[export\] extra"):
        export_onnx(learner, tmp_path / "x.onnx", torch.zeros(4, 3, 20))
    assert not (tmp_path / "x.onnx").exists()


def test_evaluating_the_exported_model_gives_the_runs_numbers(tiny_run: Path, tmp_path: Path) -> None:
    from flockrl.evaluate import evaluate

    path = tmp_path / "policy.onnx"
    export_run(tiny_run, path)
    deployed = evaluate(onnx=path, episodes=12, out=tmp_path / "onnx-eval.json")
    learned = evaluate(tiny_run, episodes=12, out=tmp_path / "learned-eval.json")
    assert deployed["policy"] == "onnx" and deployed["onnx"] == str(path) and deployed["run"] is None
    assert deployed["env"] == learned["env"] and deployed["trained"]["episodes"] == 8
    assert deployed["return"]["mean"] == pytest.approx(learned["return"]["mean"], abs=1e-4)
    for k in ("collisions_per_1000", "obstacle_hits_per_1000", "lost_links_per_1000"):
        assert deployed[k]["mean"] == learned[k]["mean"], k
    assert json.loads((tmp_path / "onnx-eval.json").read_text())["policy"] == "onnx"
    with pytest.raises(ValueError, match="evaluated alone"):
        evaluate(tiny_run, onnx=path, episodes=2)
    with pytest.raises(ValueError, match="observation size"):  # the model's sizes are fixed
        evaluate(onnx=path, episodes=2, n_agents=4)
    # a file that is not a model, and a model that flockrl did not write
    (tmp_path / "bad.onnx").write_bytes(b"not a model")
    with pytest.raises(ValueError, match="not a readable ONNX model"):
        evaluate(onnx=tmp_path / "bad.onnx", episodes=2)
    model = onnx.load(path)
    del model.metadata_props[:]
    onnx.save(model, tmp_path / "foreign.onnx")
    with pytest.raises(ValueError, match="not written by flockrl export"):
        evaluate(onnx=tmp_path / "foreign.onnx", episodes=2)
    with pytest.raises(FileNotFoundError, match="no ONNX model"):
        evaluate(onnx=tmp_path / "missing.onnx", episodes=2)


def test_a_run_on_a_pettingzoo_env_exports_with_its_action_bounds(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from flockrl.cli import _print_best
    from flockrl.evaluate import evaluate

    cfg, env = resolve_config(None, {"episodes": 6, "num_envs": 2, "batch_size": 16, "buffer_size": 500,
                                     "learning_starts": 20, "train_every": 10, "progress": False,
                                     "tensorboard": False, "num_units": 8, "bias_every": 0,
                                     "env": "flockrl.envs:parallel_env",
                                     "env_kwargs": {"n_agents": 2, "n_obstacles": 0, "max_steps": 10}},
                              None)
    run = tmp_path / "pz"
    train(cfg, env, run)
    # a best.pt is kept, and flockrl evaluate tests it on its return: the hint says how
    assert (run / "checkpoints" / "best.pt").is_file()
    capsys.readouterr()
    _print_best(run)
    assert "best.pt: reward_total" in capsys.readouterr().err
    from flockrl.cli import main
    assert main(["render", str(run), "--out", str(tmp_path / "pz.gif")]) == 0  # the env's own frames
    assert (tmp_path / "pz.gif").is_file()
    res = export_run(run)
    assert res["env"] == "flockrl.envs:parallel_env" and res["input"][1] == 2
    meta = {p.key: p.value for p in onnx.load(run / "policy.onnx").metadata_props}
    assert json.loads(meta["flockrl.env_kwargs"])["n_agents"] == 2
    assert np.array(json.loads(meta["flockrl.action_low"])).shape == (2, 2)
    # the values, not only the shape: each agent's Box in flockrl.envs:parallel_env is [-1, 1]^2
    assert json.loads(meta["flockrl.action_low"]) == [[-1.0, -1.0], [-1.0, -1.0]]
    assert json.loads(meta["flockrl.action_high"]) == [[1.0, 1.0], [1.0, 1.0]]
    assert "flockrl.env_config" not in meta
    from flockrl.algos import make_learner as make
    from flockrl.evaluate import restore_learner

    learner = make("matd3", 2, res["input"][2], 2, "cpu", num_units=8)
    restore_learner(learner, run)
    obs = torch.randn(9, 2, res["input"][2])
    np.testing.assert_allclose(_run(run / "policy.onnx", obs.numpy()), _by_hand(learner.actor, obs, False),
                               atol=1e-5)
    # the deployed model scores what the run's own policy scores, in the env its metadata names
    deployed = evaluate(onnx=run / "policy.onnx", episodes=3, seed=40)
    own = evaluate(run, episodes=3, seed=40, out=tmp_path / "own.json")
    assert deployed["return"]["mean"] == pytest.approx(own["return"]["mean"], rel=1e-4)
    assert deployed["policy"] == "onnx" and deployed["env"] == own["env"] and "file" not in deployed
    with pytest.raises(ValueError, match="evaluated as it trained: no other agent"):
        evaluate(onnx=run / "policy.onnx", episodes=2, n_obstacles=4)

    def edited(key: str, value: str) -> Path:
        model = onnx.load(run / "policy.onnx")
        for p in model.metadata_props:
            if p.key == key:
                p.value = value
        path = tmp_path / f"edited-{len(list(tmp_path.glob('edited-*')))}.onnx"
        onnx.save(model, path)
        return path

    # a factory from another package is imported only when trusted
    with pytest.raises(ValueError, match="names the env 'mpe2:simple_spread_v4', not one of flockrl's"):
        evaluate(onnx=edited("flockrl.env", "mpe2:simple_spread_v4"), episodes=2)
    # and the env it names must still take the model's observations and actions
    three = edited("flockrl.env_kwargs", json.dumps({"n_agents": 3, "n_obstacles": 0, "max_steps": 10}))
    with pytest.raises(ValueError, match="the model takes 2 agents' observations of 8 values"):
        evaluate(onnx=three, episodes=2)
    with pytest.raises(ValueError, match="its PettingZoo env metadata .* is unusable"):
        evaluate(onnx=edited("flockrl.env_kwargs", "[1]"), episodes=2)


def test_a_models_metadata_is_checked_before_it_is_used(tiny_run: Path, tmp_path: Path) -> None:
    """An ONNX file is input like a checkpoint: the env module it names is imported only when
    it is flockrl's own or the caller trusts it, and a broken env config or an observation size
    that does not fit names the file."""
    import onnx

    from flockrl.export import OnnxPolicy

    src = tmp_path / "policy.onnx"
    export_run(tiny_run, src)

    def edited(key: str, value: str) -> Path:
        model = onnx.load(src)
        for p in model.metadata_props:
            if p.key == key:
                p.value = value
        path = tmp_path / f"{key}-{len(list(tmp_path.iterdir()))}.onnx"  # one file per edit
        onnx.save(model, path)
        return path

    OnnxPolicy(src)  # flockrl's own env: imported without being told
    foreign = edited("flockrl.env", "json:JSONDecoder")
    with pytest.raises(ValueError, match="names the env 'json:JSONDecoder', not one of flockrl's"):
        OnnxPolicy(foreign)
    with pytest.raises(ValueError, match="not one of flockrl's"):  # a name that only starts alike
        OnnxPolicy(edited("flockrl.env", "flockrl_extras:Flock"))
    with pytest.raises(ValueError, match="has a flocking env config but names 'json:JSONDecoder'"):
        OnnxPolicy(foreign, trust_env=True)  # imported when trusted, then found no flocking env
    with pytest.raises(ValueError, match="env_config metadata is unusable: expected a mapping"):
        OnnxPolicy(edited("flockrl.env_config", "[1]"))
    with pytest.raises(ValueError, match="takes observations of 99 values, its env config gives 14"):
        OnnxPolicy(edited("flockrl.obs_dim", "99"))
