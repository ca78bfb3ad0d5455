"""A subclass of FlockingEnv with another reward, named by TrainConfig.env = 'module:Class':
trained on, evaluated, reported and bias-measured in its own reward."""

from pathlib import Path

import numpy as np
import pytest
import torch

from flockrl.config import FlockingConfig
from flockrl.envs import FlockingEnv, flocking_class

MODULE = '''
import torch
from flockrl.envs import FlockingEnv


class GoalOnly(FlockingEnv):
    """The paper's goal term; no comm or obstacle term; +1 per agent and step as the fourth."""

    def reward_parts(self, f):
        parts = super().reward_parts(f)
        parts[1:3] = 0.0
        parts[3] = 1.0
        return parts


class Constant(FlockingEnv):
    """A reward of exactly 1 per agent and step (0.25 in each part)."""

    def reward_parts(self, f):
        return torch.full((4, *f.slot_dist.shape), 0.25)
'''

@pytest.fixture
def module(write_module) -> str:
    return write_module("myflock", MODULE)


def test_a_subclass_changes_the_reward_and_nothing_else(module: str) -> None:
    cls = flocking_class(f"{module}:GoalOnly")
    assert cls is not None and cls.__name__ == "GoalOnly" and issubclass(cls, FlockingEnv)
    assert flocking_class("flocking") is FlockingEnv
    cfg = FlockingConfig(n_agents=3, n_obstacles=4, max_steps=12)
    mine, paper = cls(cfg, num_envs=6), FlockingEnv(cfg, num_envs=6)
    assert torch.equal(mine.reset(seed=3), paper.reset(seed=3))
    g = torch.Generator().manual_seed(0)
    for _ in range(15):  # past one episode end, so resets are compared too
        a = torch.rand(6, 3, 2, generator=g) * 2 - 1
        o1, r1, te1, tr1, i1 = mine.step(a)
        o2, r2, te2, tr2, i2 = paper.step(a)
        assert torch.equal(o1, o2) and torch.equal(te1, te2) and torch.equal(tr1, tr2)
        p1, p2 = i1["reward_parts"], i2["reward_parts"]
        assert torch.equal(p1[..., 0], p2[..., 0])  # the goal term is the paper's
        assert torch.equal(p1[..., 1:3], torch.zeros_like(p1[..., 1:3]))
        assert torch.equal(p1[..., 3], torch.ones_like(p1[..., 3]))
        assert torch.allclose(r1, p2[..., 0] + 1.0) and torch.allclose(r2, p2.sum(-1))
        for k in ("collisions", "obstacle_hits", "lost_links"):  # events are the world's
            assert torch.equal(i1["events"][k], i2["events"][k])


def test_the_pettingzoo_adapter_steps_a_subclass(module: str, tiny_env: dict) -> None:
    from pettingzoo.test import parallel_api_test

    from flockrl.envs.pettingzoo import FlockingParallelEnv

    cls = flocking_class(f"{module}:Constant")
    env = FlockingParallelEnv(FlockingConfig(**tiny_env), env_class=cls)
    env.reset(seed=0)
    _, rewards, *_ = env.step({a: np.zeros(2, np.float32) for a in env.agents})
    assert rewards == {a: pytest.approx(1.0) for a in env.possible_agents}
    parallel_api_test(FlockingParallelEnv(FlockingConfig(**tiny_env), env_class=cls), num_cycles=20)
    with pytest.raises(TypeError, match="env_class must be FlockingEnv or a subclass"):
        FlockingParallelEnv(env_class=dict)  # type: ignore[arg-type]


def test_the_compiled_step_refuses_a_class_with_its_own_reward(module: str) -> None:
    cls = flocking_class(f"{module}:Constant")
    with pytest.raises(ValueError, match="Constant overrides reward_parts"):
        cls(FlockingConfig(n_agents=3, n_obstacles=2), num_envs=2, compile=True)
    assert flocking_class("flockrl.envs:parallel_env") is None  # a PettingZoo factory
    with pytest.raises(ValueError, match="cannot import 'nosuchmodule'"):
        flocking_class("nosuchmodule:Env")


def test_bias_is_measured_against_the_classes_own_reward(module: str, tiny_env: dict) -> None:
    from flockrl.algos import make_learner
    from flockrl.train import measure_bias

    cls = flocking_class(f"{module}:Constant")
    cfg = FlockingConfig(**tiny_env)
    learner = make_learner("matd3", 3, cfg.obs_dim, 2)
    row = measure_bias(learner, cfg, worlds=2, seed=0, tail=5, env_class=cls)
    # reward 1 every step: the return from step t sums gamma^k over the T + tail - t steps left
    gamma, steps, total = learner.config.gamma, cfg.max_steps, cfg.max_steps + 5
    expected = sum(sum(gamma ** k for k in range(total - t)) for t in range(steps)) / steps
    assert row["mc_return"] == pytest.approx([expected] * 3, rel=1e-5)


def test_train_evaluate_and_report_use_the_runs_class(module: str, tmp_path: Path, tiny_train: dict,
                                                     tiny_env: dict) -> None:
    import csv

    from flockrl.evaluate import evaluate
    from flockrl.report import make_report
    from flockrl.train import load_run_config, resolve_config, train

    cfg, env = resolve_config(None, {**tiny_train, "env": f"{module}:Constant"}, tiny_env)
    run = tmp_path / "run"
    train(cfg, env, run)
    assert load_run_config(run)[0].env == "myflock:Constant"
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert len(rows) == 8 and all(float(r["reward_total"]) == pytest.approx(10.0) for r in rows)
    bias = list(csv.DictReader((run / "bias.csv").open()))
    assert bias and float(bias[0]["mc_return_0"]) > 9.0  # the constant reward, not the paper's

    res = evaluate(run, episodes=6, num_envs=3)
    assert res["return"]["mean"] == pytest.approx(10.0)  # 1 per step, 10 steps
    assert res["reward_goal"]["mean"] == pytest.approx(2.5)
    assert evaluate(run, policy="baseline", episodes=4)["return"]["mean"] == pytest.approx(10.0)

    report = make_report([run], tmp_path / "rep", episodes=4, gifs=False)
    text = report.read_text()
    assert "| return | 10 [10, 10] | 10 [10, 10] | 10 [10, 10] |" in text  # run, baseline, random


def test_the_shipped_reward_example_costs_speed_and_nothing_else(monkeypatch: pytest.MonkeyPatch,
                                                                 ) -> None:
    """examples/smooth_flock.py, the class docs/environment.md shows: the paper's reward minus
    0.1 |v|^2 per agent and step, in the separation term, with the world's dynamics."""
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "examples"))
    cls = flocking_class("smooth_flock:SmoothFlock")
    assert cls is not None and cls.speed_cost == 0.1
    cfg = FlockingConfig(n_agents=4, n_obstacles=3, max_steps=50)
    mine, paper = cls(cfg, num_envs=5), FlockingEnv(cfg, num_envs=5)
    mine.reset(seed=1), paper.reset(seed=1)
    g = torch.Generator().manual_seed(2)
    for _ in range(10):  # within one episode: state.velocities are the step's own
        a = torch.rand(5, 4, 2, generator=g) * 2 - 1
        o1, r1, *_, i1 = mine.step(a)
        o2, r2, *_, i2 = paper.step(a)
        assert torch.equal(o1, o2)
        speed2 = (mine.state.velocities ** 2).sum(-1)  # (E, N)
        assert speed2.min() > 0  # the cost is really exercised
        assert torch.allclose(r1, r2 - 0.1 * speed2, atol=1e-5)
        assert torch.equal(i1["reward_parts"][..., :3], i2["reward_parts"][..., :3])
        assert torch.allclose(i1["reward_parts"][..., 3], i2["reward_parts"][..., 3] - 0.1 * speed2,
                              atol=1e-5)


def test_the_docs_show_the_shipped_reward_example() -> None:
    """docs/environment.md's SmoothFlock block is examples/smooth_flock.py's code (docstrings,
    comments and layout aside), so the copy a reader takes is the one the test above checks."""
    import ast

    def code(source: str) -> list[str]:
        tree = ast.parse(source)
        for node in ast.walk(tree):  # drop docstrings
            body = getattr(node, "body", None)
            if (isinstance(body, list) and body and isinstance(body[0], ast.Expr)
                    and isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str)):
                node.body = body[1:]  # type: ignore[attr-defined]
        return [ast.dump(n) for n in tree.body if not isinstance(n, ast.ImportFrom) or n.module != "__future__"]

    root = Path(__file__).resolve().parents[1]
    doc = (root / "docs" / "environment.md").read_text()
    block = doc.split("```python\n# examples/smooth_flock.py", 1)[1].split("```", 1)[0]
    block = block.split("\n", 1)[1]  # past the rest of the file-name line
    assert code(block) == code((root / "examples" / "smooth_flock.py").read_text())


def test_a_reward_hook_of_the_wrong_shape_is_named() -> None:
    """reward_parts must return (4, N, E); a transposed (4, E, N) failed inside the episode
    sums with a bare broadcast error, after the run folder was made."""

    class Transposed(FlockingEnv):
        def reward_parts(self, f):
            return super().reward_parts(f).transpose(1, 2)

    env = Transposed(FlockingConfig(n_agents=3, n_obstacles=0), num_envs=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"Transposed.reward_parts: expected shape \(4, 3, 2\) "
                                         r"\(parts, agents, worlds\), got \(4, 2, 3\)"):
        env.step(torch.zeros(2, 3, 2))
