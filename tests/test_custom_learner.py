"""A subclass of MATD3 named by TrainConfig.algo = 'module:Class': trained, resumed, evaluated,
bias-measured, reported, swept and exported as itself."""

import csv
from pathlib import Path

import pytest
import torch

from flockrl.algos import MADDPG, MATD3, algo_label, learner_class, learner_config, make_learner
from flockrl.cli import main

MODULE = '''
from flockrl.algos import MADDPG, MATD3


class MeanTwin(MATD3):
    """Bootstraps from the mean of its two critics instead of their minimum."""

    def target_value(self, next_q):
        return next_q.mean(0)


class Shifted(MADDPG):
    """MADDPG whose bootstrapped value is its critic's plus 100 (an oracle for the bias log)."""

    def target_value(self, next_q):
        return next_q[0] + 100.0


class Wide(MATD3):
    """Its own defaults: wider networks, no regulariser."""

    @staticmethod
    def default_config(**over):
        from flockrl.algos.matd3 import MATD3Config

        return MATD3Config(**{"num_units": 128, "action_reg": 0.0, **over})


class BadTarget(MATD3):
    """Returns the twins' values unreduced, (K, N, B) instead of (N, B)."""

    def target_value(self, next_q):
        return next_q


NOT_A_LEARNER = 3
'''

@pytest.fixture
def module(write_module) -> str:
    return write_module("myalgos", MODULE)


def test_algo_names_a_builtin_or_a_subclass(module: str) -> None:
    assert learner_class("matd3") is MATD3 and learner_class("MADDPG") is MADDPG
    cls = learner_class(f"{module}:MeanTwin")
    assert cls.__name__ == "MeanTwin" and issubclass(cls, MATD3)
    # a subclass starts from its parent's defaults: MADDPG's one critic, no delay, no smoothing
    cfg = learner_config(f"{module}:Shifted", lr_actor=1e-3)
    assert (cfg.n_critics, cfg.policy_delay, cfg.target_noise, cfg.lr_actor) == (1, 1, 0.0, 1e-3)
    assert learner_config(f"{module}:MeanTwin").n_critics == 2
    assert type(make_learner(f"{module}:Shifted", 2, 4, 2)).__name__ == "Shifted"
    assert (algo_label("matd3"), algo_label(f"{module}:MeanTwin")) == ("MATD3", "MeanTwin")
    with pytest.raises(ValueError, match="algo must be 'matd3', 'maddpg' or 'module:Class'"):
        learner_class("td3")
    with pytest.raises(ValueError, match="algo 'nosuchmodule:X': cannot import 'nosuchmodule'"):
        learner_class("nosuchmodule:X")
    with pytest.raises(ValueError, match="'myalgos' has no 'Missing'"):
        learner_class(f"{module}:Missing")
    for spec in (f"{module}:NOT_A_LEARNER", "collections:OrderedDict"):
        with pytest.raises(ValueError, match="is not a subclass of flockrl.algos.MATD3"):
            learner_class(spec)


def test_the_bias_log_reports_the_value_the_subclass_bootstraps_from(module: str, tiny_env: dict) -> None:
    from flockrl.config import FlockingConfig
    from flockrl.train import measure_bias

    cfg = FlockingConfig(**tiny_env)
    learner = make_learner(f"{module}:Shifted", 3, cfg.obs_dim, 2)
    row = measure_bias(learner, cfg, worlds=2, seed=0, tail=3)
    assert row["q_min"] == pytest.approx([q + 100.0 for q in row["q"]], rel=1e-6)


def test_train_resume_evaluate_report_and_sweep_use_the_subclass(module: str, tmp_path: Path,
                                                                 tiny_train: dict, tiny_env: dict) -> None:
    from flockrl.evaluate import evaluate, load_learner
    from flockrl.report import make_report
    from flockrl.sweep import expand
    from flockrl.train import load_run_config, resolve_config, train

    spec = f"{module}:MeanTwin"
    cfg, env = resolve_config(None, {**tiny_train, "algo": spec}, tiny_env)
    run = tmp_path / "run"
    train(cfg, env, run)
    assert load_run_config(run)[0].algo == spec
    learner = load_learner(run)[0]
    assert type(learner).__name__ == "MeanTwin" and learner.n_updates > 0
    bias = list(csv.DictReader((run / "bias.csv").open()))
    q = torch.tensor([[float(r[f"q_{i}"]) for i in range(3)] for r in bias])
    q_min = torch.tensor([[float(r[f"q_min_{i}"]) for i in range(3)] for r in bias])
    assert not torch.allclose(q, q_min)  # the mean of two critics, not critic 1's value

    # a longer run resumes from the checkpoint as the same class
    cfg2, env2 = resolve_config(None, {**tiny_train, "algo": spec, "episodes": 12}, tiny_env)
    train(cfg2, env2, run, resume=True)
    assert type(load_learner(run)[0]).__name__ == "MeanTwin"
    assert evaluate(run, episodes=4, num_envs=2)["return"]["mean"] < 0

    text = make_report([run], tmp_path / "rep", episodes=4, gifs=False).read_text()
    assert "| MeanTwin |" in text and "MeanTwin s0" in text
    assert text.splitlines()[0] == "# flockrl report: MeanTwin"  # its class name, as the groups

    names = [t.name for t in expand({"name": "x", "algos": ["matd3", spec], "seeds": [1]})]
    assert names == ["matd3-s1", "myalgos_MeanTwin-s1"]


def test_the_command_line_trains_exports_and_refuses_by_name(
        module: str, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    tiny = ["--episodes", "8", "--num-envs", "4", "--batch-size", "16", "--buffer-size", "500",
            "--learning-starts", "40", "--train-every", "10", "--no-progress", "--no-tensorboard",
            "--num-units", "16", "--agents", "3", "--obstacles", "2", "--max-steps", "10"]
    run = tmp_path / "cli"
    assert main(["train", "--algo", f"{module}:Shifted", *tiny, "--out", str(run)]) == 0
    assert main(["export", str(run)]) == 0 and (run / "policy.onnx").is_file()
    capsys.readouterr()
    assert main(["train", "--algo", f"{module}:NOT_A_LEARNER", *tiny, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "TrainConfig.algo" in err and "is not a subclass of flockrl.algos.MATD3" in err
    assert not (tmp_path / "x").exists()


def test_the_shipped_example_learner_is_a_valid_algo(monkeypatch: pytest.MonkeyPatch) -> None:
    examples = Path(__file__).resolve().parents[1] / "examples"
    monkeypatch.syspath_prepend(str(examples))
    cls = learner_class("mean_twin:MeanTwin")
    learner = cls(2, 3, 2)
    next_q = torch.tensor([[[1.0, 4.0]], [[3.0, 0.0]]]).expand(2, 2, 2)  # (K=2, N=2, B=2)
    assert torch.equal(learner.target_value(next_q), torch.tensor([[2.0, 2.0], [2.0, 2.0]]))
    assert learner.config == learner_config("matd3")  # MATD3's defaults


def test_a_class_default_the_run_gives_another_value_is_said(module: str, tmp_path: Path) -> None:
    """TrainConfig passes every learner field it has, so a subclass's own default_config
    (num_units 128, action_reg 0) is replaced by the run's values (64, 1e-3): the run's config
    is the record, and the trainer says which class defaults it replaced."""
    from flockrl.train import Trainer, resolve_config

    small = {"episodes": 4, "num_envs": 2, "batch_size": 8, "buffer_size": 200,
             "learning_starts": 20, "progress": False, "tensorboard": False, "val_episodes": 0}
    cfg, env = resolve_config(None, {**small, "algo": f"{module}:Wide"},
                              {"n_agents": 2, "n_obstacles": 0, "max_steps": 5})
    with pytest.warns(UserWarning, match=r"num_units=64 \(its default_config says 128\), "
                                         r"action_reg=0.001 \(its default_config says 0.0\)"):
        t = Trainer(cfg, env, tmp_path / "wide")
    assert t.learner.config.num_units == 64
    t.close()
    cfg, env = resolve_config(None, {**small, "algo": f"{module}:Wide", "num_units": 128,
                                     "action_reg": 0.0},
                              {"n_agents": 2, "n_obstacles": 0, "max_steps": 5})
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Trainer(cfg, env, tmp_path / "wide2").close()  # the class's values given: nothing said


def test_a_target_value_hook_of_the_wrong_shape_is_named(module: str) -> None:
    from batches import random_batch

    learner = make_learner(f"{module}:BadTarget", 2, 3, 2, num_units=8)
    with pytest.raises(ValueError, match=r"BadTarget.target_value: expected shape \(2, 4\) "
                                         r"\(agents, batch\), got \(2, 2, 4\)"):
        learner.update(random_batch(2, 4, 3, 2, terminal_rate=0.0))
