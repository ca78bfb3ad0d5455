"""flockrl evaluate on a run trained on a PettingZoo env: which episodes it runs, their returns
against a hand roll-out, the files it writes, what it refuses, and compare reading them."""

import dataclasses
import json
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest
import torch
from gymnasium import spaces

from flockrl.envs.vector import PettingZooVecEnv
from flockrl.evaluate import evaluate
from flockrl.pettingzoo_eval import UniformPolicy, run_seeded_episodes
from flockrl.train import resolve_config, train

PZ = {"env": "flockrl.envs:parallel_env", "env_kwargs": {"n_agents": 2, "n_obstacles": 0, "max_steps": 10}}


class SeedEchoEnv:
    """A ParallelEnv whose episode seeded ``s`` lasts ``1 + s % 4`` steps and pays agent ``i``
    ``s + i / 10`` per step (``+ action[0]`` for the action check), so a return names its seed."""

    possible_agents: ClassVar[list[str]] = ["a", "b"]

    def __init__(self) -> None:
        self.agents: list[str] = []

    def observation_space(self, agent: str) -> spaces.Box:
        return spaces.Box(-1.0, 1.0, (3,), np.float32)

    def action_space(self, agent: str) -> spaces.Box:
        return spaces.Box(0.0, 1.0, (1,), np.float32)

    def reset(self, seed: int | None = None, options: Any = None) -> tuple[dict, dict]:
        self.seed, self.t, self.agents = int(seed or 0), 0, list(self.possible_agents)
        return {a: np.zeros(3, np.float32) for a in self.agents}, {}

    def step(self, actions: dict) -> tuple[dict, ...]:
        self.t += 1
        end = self.t >= 1 + self.seed % 4
        rew = {a: self.seed + i / 10 + float(actions[a][0]) for i, a in enumerate(self.agents)}
        obs = {a: np.zeros(3, np.float32) for a in self.agents}
        trunc = dict.fromkeys(self.agents, end)
        if end:
            self.agents = []
        return obs, rew, dict.fromkeys(self.possible_agents, False), trunc, {}


@pytest.mark.parametrize("num_envs", [1, 3, 5])
def test_episode_k_is_the_one_seeded_seed_plus_k(num_envs: int) -> None:
    env = PettingZooVecEnv(SeedEchoEnv, num_envs)
    zero = lambda obs: torch.full((*obs.shape[:-1], 1), -1.0)  # the Box's low end: action 0
    ep = run_seeded_episodes(env, zero, episodes=7, seed=40)
    seeds = np.arange(40, 47)
    length = 1 + seeds % 4
    assert ep["length"].tolist() == length.tolist()
    expected = np.stack([seeds * length, (seeds + 0.1) * length], 1)
    np.testing.assert_allclose(ep["return"].numpy(), expected, rtol=1e-6)


def test_episodes_that_never_end_are_refused() -> None:
    env = PettingZooVecEnv(SeedEchoEnv, 2)
    with pytest.raises(RuntimeError, match="1 of 2 evaluation episodes did not end within 1 steps"):
        run_seeded_episodes(env, UniformPolicy(1, 0), episodes=2, seed=3, max_steps=1)


def test_uniform_policy_covers_the_box_and_repeats_under_its_seed() -> None:
    obs = torch.zeros(4000, 2, 3)
    a = UniformPolicy(1, 5)(obs)
    assert a.shape == (4000, 2, 1) and -1 <= a.min() < -0.99 and 0.99 < a.max() <= 1
    assert torch.equal(a, UniformPolicy(1, 5)(obs)) and not torch.equal(a, UniformPolicy(1, 6)(obs))


@pytest.fixture(scope="module")
def pz_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("pz") / "run"
    tiny = {"episodes": 12, "num_envs": 4, "batch_size": 16, "buffer_size": 500,
            "learning_starts": 40, "train_every": 10, "tensorboard": False, "progress": False,
            "num_units": 16, "checkpoint_every": 4, "val_every": 4, "val_episodes": 2,
            "bias_every": 4, "bias_worlds": 3}
    train(*resolve_config(None, {**tiny, **PZ}), run)
    return run


def test_a_learned_policy_scores_what_a_hand_roll_out_scores(pz_run: Path) -> None:
    from pz_oracle import hand_returns

    from flockrl.algos import make_learner
    from flockrl.evaluate import restore_learner
    from flockrl.run_config import learner_overrides, load_run_config

    res = evaluate(pz_run, episodes=5, seed=321, num_envs=2)
    assert res["file"] == str(pz_run / "eval.json")
    on_disk = json.loads((pz_run / "eval.json").read_text())
    assert on_disk["episodes"] == 5 and on_disk["policy"] == "learned"
    assert on_disk["env"] == {"env": PZ["env"], "env_kwargs": PZ["env_kwargs"]}
    assert on_disk["trained"]["episodes"] == 12
    # oracle: each episode by hand in a plain ParallelEnv, seeded 321 + k
    cfg, _ = load_run_config(pz_run)
    learner = make_learner(cfg.algo, 2, 8, 2, "cpu", **learner_overrides(cfg))
    restore_learner(learner, pz_run)
    returns = hand_returns(learner.act, PZ["env_kwargs"], range(321, 326))
    per_agent = np.mean(returns, 0)
    assert on_disk["return"]["mean"] == pytest.approx(float(per_agent.mean()), rel=1e-5)
    assert [v["mean"] for v in on_disk["return_per_agent"].values()] == pytest.approx(per_agent.tolist(), rel=1e-5)
    assert list(on_disk["return_per_agent"]) == ["uav_0", "uav_1"]
    assert on_disk["episode_length"]["mean"] == 10
    lo, hi = on_disk["return"]["ci95"]
    assert lo <= on_disk["return"]["mean"] <= hi
    # the same episodes whatever the number of worlds
    again = evaluate(pz_run, episodes=5, seed=321, num_envs=5, out=pz_run / "again.json")
    assert again["return"] == on_disk["return"]


def test_random_actions_and_best_pt_go_to_their_own_files(pz_run: Path) -> None:
    rnd = evaluate(pz_run, policy="random", episodes=4, seed=9)
    assert rnd["file"] == str(pz_run / "eval_random.json") and "checkpoint" not in rnd
    assert rnd["return"] == evaluate(pz_run, policy="random", episodes=4, seed=9,
                                     out=pz_run / "r2.json")["return"]
    best = evaluate(pz_run, episodes=2, checkpoint="best")
    assert best["file"] == str(pz_run / "eval_best.json")
    assert best["checkpoint"].endswith("best.pt")


def test_what_a_pettingzoo_run_cannot_be_evaluated_with_is_named(pz_run: Path) -> None:
    with pytest.raises(ValueError, match="no scripted controller: policy must be 'learned' or 'random'"):
        evaluate(pz_run, policy="baseline", episodes=2)
    with pytest.raises(ValueError, match="evaluated as it trained: no other agent or obstacle counts"):
        evaluate(pz_run, episodes=2, n_obstacles=3)


def test_compare_reads_pettingzoo_evaluations(pz_run: Path, tmp_path: Path) -> None:
    import shutil

    from flockrl.report.compare import compare_runs

    evaluate(pz_run, episodes=5, seed=321)
    twin = tmp_path / "twin"
    shutil.copytree(pz_run, twin)
    text = compare_runs([pz_run, twin])  # default metrics for PettingZoo runs
    assert "| return |" in text and "| episode_length |" in text and "success_rate" not in text
    assert "| critic_bias |" in compare_runs([pz_run, twin], ["return", "critic_bias"])
    with pytest.raises(ValueError, match="evaluated on \\['return', 'episode_length'\\] \\(and "
                                         "critic_bias from bias.csv\\) only, not \\['success_rate'\\]"):
        compare_runs([pz_run], ["success_rate", "return"])


def test_a_pettingzoo_runs_config_holds_no_flocking_options(pz_run: Path, tmp_path: Path) -> None:
    """config.yaml's env section is empty (the flocking env's options would not apply); a run
    saved before, with the default flocking options there, reads the same."""
    import shutil

    import yaml

    from flockrl.config import FlockingConfig
    from flockrl.run_config import load_run_config

    saved = yaml.safe_load((pz_run / "config.yaml").read_text())
    assert saved["env"] == {} and saved["train"]["env_kwargs"] == PZ["env_kwargs"]
    older = tmp_path / "older"
    shutil.copytree(pz_run, older)
    cfg, env_cfg = load_run_config(pz_run)
    (older / "config.yaml").write_text(yaml.safe_dump({**saved, "env": dataclasses.asdict(FlockingConfig())}))
    assert load_run_config(older) == (cfg, env_cfg) and env_cfg == FlockingConfig()


def test_a_pettingzoo_run_measures_its_critics_bias(pz_run: Path) -> None:
    """bias.csv: a row per bias_every episodes, the Monte Carlo returns of episodes run 10 +
    100 steps (flockrl's adapter is told max_steps=110), as negative as its rewards."""
    import pandas as pd

    bias = pd.read_csv(pz_run / "bias.csv")
    assert bias["episode"].tolist() == [4, 8, 12]
    assert set(bias.columns) >= {f"{k}_{i}" for k in ("q", "q_min", "mc_return", "bias") for i in (0, 1)}
    np.testing.assert_allclose(bias["bias_0"], bias["q_0"] - bias["mc_return_0"], rtol=1e-5)
    assert (bias["mc_return_0"] < 0).all() and bias.notna().all().all()


class SmallEchoEnv(SeedEchoEnv):
    """SeedEchoEnv on ``seed % 7``: rewards a float32 critic can square."""

    def reset(self, seed: int | None = None, options: Any = None) -> tuple[dict, dict]:
        return super().reset(None if seed is None else seed % 7, options)


def test_an_env_that_cannot_run_longer_is_trained_without_the_measurement(tmp_path: Path) -> None:
    tiny = {"episodes": 4, "num_envs": 2, "batch_size": 8, "buffer_size": 100, "learning_starts": 8,
            "train_every": 4, "tensorboard": False, "progress": False, "num_units": 8,
            "checkpoint_every": 4, "val_episodes": 0, "bias_every": 1}
    with pytest.warns(RuntimeWarning, match="'test_pettingzoo_eval:SmallEchoEnv': the overestimation "
                                            "bias is not measured .* the env states no episode length"):
        train(*resolve_config(None, {**tiny, "env": "test_pettingzoo_eval:SmallEchoEnv"}), tmp_path / "r")
    assert (tmp_path / "r" / "bias.csv").read_text().count("\n") == 1  # the header only


def test_a_report_evaluates_pettingzoo_runs_against_random_actions(pz_run: Path, tmp_path: Path) -> None:
    import shutil

    import yaml

    from flockrl.report import make_report

    runs = [tmp_path / "s0", tmp_path / "s1"]
    for seed, run in enumerate(runs):
        shutil.copytree(pz_run, run)
        for f in run.glob("eval*.json"):
            f.unlink()
        cfg = yaml.safe_load((run / "config.yaml").read_text())
        cfg["train"]["seed"] = seed
        (run / "config.yaml").write_text(yaml.safe_dump(cfg))
    text = make_report(runs, tmp_path / "report", episodes=4).read_text()
    assert (tmp_path / "report" / "MATD3-s0.gif").is_file() and "drawn by the env" in text
    assert "scripted potential-field baseline" not in text  # the flocking env's references
    section = text[text.index("### PettingZoo env `flockrl.envs:parallel_env`"):]
    assert "| metric | MATD3 s0 | MATD3 s1 | random |" in section
    assert "| episode_length | 10 [10, 10] | 10 [10, 10] | 10 [10, 10] |" in section
    assert "Over seeds" in section and "No flocking-env run" not in text
    assert "| critic_bias |" in section and "Q - Monte Carlo return" in section
    assert "overestimation.png" in text and (tmp_path / "report" / "overestimation.png").is_file()
    rnd = json.loads((tmp_path / "report" / "eval_random_pettingzoo.json").read_text())
    assert rnd["policy"] == "random" and rnd["episodes"] == 4 and rnd["seed"] == 10_000
    assert json.loads((runs[0] / "eval.json").read_text())["return"] == \
        json.loads((runs[1] / "eval.json").read_text())["return"]  # the same policy, same episodes


def test_render_writes_the_envs_frames_of_the_episode_evaluate_scores(
        pz_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import imageio.v3 as iio

    from flockrl.cli import main

    gif = tmp_path / "pz.gif"
    assert main(["render", str(pz_run), "--out", str(gif), "--seed", "77"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["length"] == 10 and shown["frames"] == 11
    assert iio.imread(gif, index=0).ndim == 3
    one = evaluate(pz_run, episodes=1, seed=77, out=tmp_path / "one.json")
    assert shown["return"] == pytest.approx(one["return"]["mean"], rel=1e-5)
    assert main(["render", str(pz_run), "--policy", "random", "--out", str(gif)]) == 0
    capsys.readouterr()
    assert main(["render", str(pz_run), "--policy", "baseline", "--out", str(gif)]) == 2
    assert "render takes --policy learned or random" in capsys.readouterr().err
