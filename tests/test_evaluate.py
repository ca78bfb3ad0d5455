"""Evaluation metrics against hand-built episodes, bootstrap intervals, determinism, errors."""

import json
import shutil
from pathlib import Path

import pytest
import torch

from flockrl.config import FlockingConfig
from flockrl.envs.flocking import FlockingEnv, WorldState
from flockrl.evaluate import EVAL_KEYS, bootstrap_ci, evaluate, summarize, with_counts
from flockrl.rollout import episode_metrics, run_episodes
from flockrl.train import resolve_config, train


def test_metrics_of_hand_built_episodes() -> None:
    """Two worlds, 3 agents, 4 steps. World 0 ends in formation with no event; in world 1
    agent 2 dives into agent 0 (one collision, its link lost) and never reaches its slot."""
    cfg = FlockingConfig(n_agents=3, n_obstacles=1, max_steps=4)
    env = FlockingEnv(cfg, num_envs=2)
    goal = torch.tensor([[1.5, 0.0], [1.5, 0.0]])
    slots = goal[:, None] + env.offsets
    pos = slots.clone()
    pos[1, 2] = slots[1, 0] + torch.tensor([-0.55, 0.0])  # outside every zone, link 0-2 lost
    env.set_state(WorldState(pos, torch.zeros(2, 3, 2), torch.tensor([[[-2.0, 1.2]], [[-2.0, 1.2]]]),
                             goal, torch.zeros(2, dtype=torch.long)))
    info = {}
    for t in range(4):
        a = torch.zeros(2, 3, 2)
        if t < 2:
            a[1, 2] = torch.tensor([1.0, 0.0])  # 0.55 -> 0.5 -> 0.4125 -> 0.347: inside 0.4
        _, _, _, trunc, info = env.step(a)
    assert trunc.all()
    m = episode_metrics(info["episode"], 3)
    assert m["in_formation"].tolist() == [1.0, 0.0]
    assert m["success"].tolist() == [1.0, 0.0]
    assert m["collisions"].tolist() == [0.0, 1.0]
    assert m["obstacle_hits"].tolist() == [0.0, 0.0]
    assert m["lost_links"].tolist() == [0.0, 0.0]  # broken at placement, repaired, not re-broken
    s = summarize({k: v for k, v in m.items()})
    assert s["collisions_per_1000"]["mean"] == pytest.approx(500.0)
    assert s["success_rate"]["mean"] == pytest.approx(0.5)
    assert s["episodes_with_collision"]["mean"] == pytest.approx(0.5)
    assert set(EVAL_KEYS) <= set(s)


def test_lost_link_and_obstacle_hit_are_counted() -> None:
    cfg = FlockingConfig(n_agents=2, n_obstacles=1, max_steps=3)
    env = FlockingEnv(cfg)
    goal = torch.tensor([[1.5, 0.0]])
    slots = goal[:, None] + env.offsets
    # agent 1 flies away from agent 0 (link breaks) and into an obstacle
    env.set_state(WorldState(slots.clone(), torch.zeros(1, 2, 2), slots[:, 1:2] + torch.tensor([0.5, 0.0]),
                             goal, torch.zeros(1, dtype=torch.long)))
    for _ in range(3):
        _, _, _, _, info = env.step(torch.tensor([[[0.0, 0.0], [1.0, 0.0]]]))
    m = episode_metrics(info["episode"], 2)
    assert m["lost_links"].item() == 1 and m["obstacle_hits"].item() == 1
    assert m["success"].item() == 0


def test_bootstrap_interval_covers_the_mean() -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(400, generator=g) + 3.0
    lo, hi = bootstrap_ci(x)
    assert lo < x.mean().item() < hi
    # for a mean of 400 normal draws the percentile interval is the normal one,
    # mean +- z * s / sqrt(n), to within the resampling noise of 2000 resamples (measured: 0.2%
    # at both levels; a 99% interval, or resamples of n / 2, would be 30-40% wider)
    s, m = x.double().std().item(), x.mean().item()
    for level, z in ((0.95, 1.959964), (0.5, 0.674490)):
        lo, hi = bootstrap_ci(x, level=level)
        assert hi - lo == pytest.approx(2 * z * s / 400 ** 0.5, rel=0.05), level
        assert (lo + hi) / 2 == pytest.approx(m, abs=0.1 * (hi - lo))
    # over many samples of the true distribution, the interval covers 3.0 about 95% of the time
    cover = 0
    for s in range(60):
        y = torch.randn(100, generator=g) + 3.0
        lo, hi = bootstrap_ci(y, n_boot=500, seed=s)
        cover += lo <= 3.0 <= hi
    assert cover >= 50


def test_bootstrap_draws_in_blocks_the_numbers_of_one_draw(monkeypatch: pytest.MonkeyPatch) -> None:
    """Resamples drawn a few rows at a time give the interval of one (n_boot, n) draw, so a
    committed evaluation's interval does not depend on the block size."""
    import flockrl.evaluate as ev

    x = torch.randn(300, generator=torch.Generator().manual_seed(5))
    g = torch.Generator().manual_seed(9)
    means = x.double()[torch.randint(0, 300, (400, 300), generator=g)].mean(1)
    want = torch.quantile(means, torch.tensor([0.025, 0.975], dtype=torch.float64)).tolist()
    assert list(bootstrap_ci(x, n_boot=400, seed=9)) == pytest.approx(want, rel=1e-12)
    monkeypatch.setattr(ev, "BOOT_BLOCK", 300 * 7)  # 7 rows a block, 400 = 57 * 7 + 1
    assert list(bootstrap_ci(x, n_boot=400, seed=9)) == pytest.approx(want, rel=1e-12)


def test_evaluation_is_deterministic_under_a_seed() -> None:
    cfg = FlockingConfig(max_steps=20)
    a = evaluate(None, policy="baseline", episodes=40, seed=123, env_cfg=cfg)
    b = evaluate(None, policy="baseline", episodes=40, seed=123, env_cfg=cfg)
    c = evaluate(None, policy="baseline", episodes=40, seed=124, env_cfg=cfg)
    assert a == b
    assert a["return"] != c["return"]


def test_run_episodes_counts_and_baseline_beats_random() -> None:
    cfg = FlockingConfig()
    from flockrl.baselines import PotentialFieldController, RandomController

    base = run_episodes(FlockingEnv(cfg, num_envs=100), PotentialFieldController(cfg), 200, seed=10_000)
    rand = run_episodes(FlockingEnv(cfg, num_envs=100), RandomController(0), 200, seed=10_000)
    assert base["return"].shape == (200,)
    assert base["return"].mean() > rand["return"].mean() + 300
    assert base["success"].mean() > 0.3 and rand["success"].mean() == 0


def test_baseline_reaches_formation_without_obstacles() -> None:
    cfg = FlockingConfig(n_obstacles=0)
    from flockrl.baselines import PotentialFieldController

    ep = run_episodes(FlockingEnv(cfg, num_envs=250), PotentialFieldController(cfg), 500, seed=10_000)
    assert ep["in_formation"].mean() >= 0.95
    assert ep["success"].mean() >= 0.95


def test_baseline_keeps_its_links_without_obstacles() -> None:
    """The damped velocity tracking: closing the whole velocity gap in one step (gain 1) set
    linked pairs oscillating across the 0.5 range, a break every second step (about 60 per
    episode at N = 5); the default gain holds the links, and the formation."""
    from flockrl.baselines import PotentialFieldController, PotentialFieldGains

    cfg = FlockingConfig(n_obstacles=0)

    def episodes(gain: float) -> dict[str, torch.Tensor]:
        policy = PotentialFieldController(cfg, PotentialFieldGains(velocity_gain=gain))
        return run_episodes(FlockingEnv(cfg, num_envs=100), policy, 100, seed=10_000)

    damped, deadbeat = episodes(PotentialFieldGains().velocity_gain), episodes(1.0)
    assert damped["lost_links"].mean() < 2 and deadbeat["lost_links"].mean() > 30
    assert damped["in_formation"].mean() == 1.0
    assert damped["return"].mean() > deadbeat["return"].mean() + 50


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("run")
    cfg, env = resolve_config(None, {"episodes": 8, "num_envs": 4, "batch_size": 16, "buffer_size": 500,
                                     "learning_starts": 40, "train_every": 10, "progress": False,
                                     "tensorboard": False, "bias_every": 8, "bias_worlds": 2,
                                     "num_units": 16}, {"n_agents": 3, "n_obstacles": 2, "max_steps": 10})
    train(cfg, env, path)
    return path


def test_learned_policy_evaluation_writes_eval_json(tiny_run: Path) -> None:
    res = evaluate(tiny_run, episodes=12, seed=10_000)
    assert (tiny_run / "eval.json").exists()
    assert res["episodes"] == 12 and res["policy"] == "learned"
    assert res["env"]["n_agents"] == 3


def test_evaluate_reads_the_run_config_once(tiny_run: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import flockrl.evaluate as ev

    calls: list[Path] = []
    real = ev.load_run_config

    def counting(run_dir: Path):  # type: ignore[no-untyped-def]
        calls.append(Path(run_dir))
        return real(run_dir)

    monkeypatch.setattr(ev, "load_run_config", counting)
    for policy in ("learned", "baseline"):
        calls.clear()
        evaluate(tiny_run, policy=policy, episodes=2, out=tiny_run / "scratch.json")
        assert calls == [tiny_run], policy


def test_other_agent_count_is_refused_with_a_reason(tiny_run: Path) -> None:
    with pytest.raises(ValueError, match="observation size"):
        evaluate(tiny_run, episodes=4, n_agents=5)


def test_corrupt_or_missing_checkpoint_names_the_file(tiny_run: Path, tmp_path: Path) -> None:
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(tiny_run, bad)
    (bad / "checkpoints" / "final.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="final.pt"):
        evaluate(bad, episodes=4)
    for f in (bad / "checkpoints").iterdir():
        f.unlink()
    with pytest.raises(FileNotFoundError, match="latest.pt"):
        evaluate(bad, episodes=4)


@pytest.mark.filterwarnings("ignore:.*replacing an evaluation of 12 episodes:UserWarning")  # an earlier test's
def test_an_earlier_checkpoint_is_evaluated_and_named(tiny_run: Path, tmp_path: Path) -> None:
    import shutil

    earlier = tmp_path / "earlier.pt"
    shutil.copy(tiny_run / "checkpoints" / "final.pt", earlier)
    res = evaluate(tiny_run, episodes=6, seed=10_000, checkpoint=earlier)
    assert res["checkpoint"] == str(earlier)
    assert res["trained"]["episodes"] == 8 and res["trained"]["updates"] > 0
    # the same weights as the final checkpoint give the same numbers
    final = evaluate(tiny_run, episodes=6, seed=10_000)
    assert res["return"] == final["return"]
    # evaluating another checkpoint does not overwrite the run's own eval.json
    own = (tiny_run / "eval.json").read_bytes()
    evaluate(tiny_run, episodes=4, seed=10_000, checkpoint=earlier)
    assert (tiny_run / "eval.json").read_bytes() == own
    with pytest.raises(ValueError, match="policy 'learned'"):
        evaluate(tiny_run, policy="baseline", episodes=4, checkpoint=earlier)


def test_a_policy_observing_k_obstacles_runs_with_any_m_at_least_k(tmp_path: Path) -> None:
    cfg, env = resolve_config(None, {"episodes": 4, "num_envs": 4, "batch_size": 16, "buffer_size": 500,
                                     "learning_starts": 40, "train_every": 10, "progress": False,
                                     "tensorboard": False, "bias_every": 0, "num_units": 16},
                              {"n_agents": 3, "n_obstacles": 2, "observed_obstacles": 2, "max_steps": 10})
    train(cfg, env, tmp_path / "k2")
    own = evaluate(tmp_path / "k2", episodes=4)
    assert own["file"] == str(tmp_path / "k2" / "eval.json")
    res = evaluate(tmp_path / "k2", episodes=4, n_obstacles=6)
    assert res["env"]["n_obstacles"] == 6 and res["env"]["observed_obstacles"] == 2
    # in another world the default file says so: eval.json stays the run's own result
    assert res["file"] == str(tmp_path / "k2" / "eval_obstacles6.json")
    assert json.loads((tmp_path / "k2" / "eval.json").read_text())["env"]["n_obstacles"] == 2
    assert json.loads((tmp_path / "k2" / "eval_obstacles6.json").read_text())["return"] == res["return"]
    base = evaluate(tmp_path / "k2", policy="baseline", episodes=4, n_agents=3, n_obstacles=6)
    assert base["file"] == str(tmp_path / "k2" / "eval_baseline_obstacles6.json")
    assert evaluate(tmp_path / "k2", policy="baseline", episodes=4, n_agents=4,
                    n_obstacles=6)["file"].endswith("eval_baseline_agents4_obstacles6.json")
    # an env differing otherwise (the Python API) is written only where out says
    assert "file" not in evaluate(tmp_path / "k2", policy="baseline", episodes=4,
                                  env_cfg=FlockingConfig(n_agents=3, n_obstacles=2, max_steps=12))
    # such a file under the run's own name (as earlier versions wrote it) is not its result
    from flockrl.report.compare import compare_runs
    from flockrl.report.runs import _eval_ok

    shutil.copy(tmp_path / "k2" / "eval_obstacles6.json", tmp_path / "k2" / "eval.json")
    moved = json.loads((tmp_path / "k2" / "eval.json").read_text())
    assert not _eval_ok(moved, 4, moved["seed"], {"n_agents": 3, "n_obstacles": 2})
    assert _eval_ok(moved, 4, moved["seed"], {"n_agents": 3, "n_obstacles": 6})
    with pytest.raises(ValueError, match="n_obstacles 6, not 2 .* not the run's own evaluation"):
        compare_runs([tmp_path / "k2"])
    with pytest.raises(ValueError, match="observes the 2 nearest obstacles"):
        evaluate(tmp_path / "k2", episodes=4, n_obstacles=1)
    # the default policy observes all M: fewer obstacles change its observation size
    with pytest.raises(ValueError, match="observed_obstacles=K runs with any M"):
        with_counts(FlockingConfig(n_obstacles=4), None, 2, learned=True)
    assert with_counts(FlockingConfig(n_obstacles=4), None, 2, learned=False).obs_dim == 6 + 8 + 4


# four hand-made episodes: per-episode counts, some above one (two collisions in an episode
# count twice per 1000 episodes, and once among the episodes with a collision)
HAND_EPISODES = {
    "success": [1.0, 0.0, 0.0, 0.0], "in_formation": [1.0, 1.0, 0.0, 1.0],
    "final_slot_distance": [0.1, 0.3, 2.0, 0.4], "collisions": [0.0, 2.0, 1.0, 0.0],
    "obstacle_hits": [3.0, 0.0, 0.0, 0.0], "lost_links": [0.0, 0.0, 4.0, 1.0],
    "agents_in_slot": [3.0, 3.0, 1.0, 3.0], "reward_goal": [-1.0, -2.0, -3.0, -4.0],
    "reward_comm": [-0.5, 0.0, 0.0, -0.5], "reward_obstacle": [0.0, 0.0, -10.0, -30.0],
    "reward_separation": [0.0, -20.0, -10.0, 0.0], "return": [-1.5, -22.0, -23.0, -34.5]}
HAND_MEANS = {"success_rate": 0.25, "in_formation_rate": 0.75, "final_slot_distance": 0.7,
              "collisions_per_1000": 750.0, "obstacle_hits_per_1000": 750.0,
              "lost_links_per_1000": 1250.0, "episodes_with_collision": 0.5,
              "episodes_with_obstacle_hit": 0.25, "return": -20.25, "reward_goal": -2.5,
              "reward_comm": -0.25, "reward_obstacle": -10.0, "reward_separation": -7.5}
# the per-episode series each interval is taken over
HAND_SERIES = {"success_rate": [1, 0, 0, 0], "in_formation_rate": [1, 1, 0, 1],
               "final_slot_distance": [0.1, 0.3, 2.0, 0.4], "collisions_per_1000": [0, 2000, 1000, 0],
               "obstacle_hits_per_1000": [3000, 0, 0, 0], "lost_links_per_1000": [0, 0, 4000, 1000],
               "episodes_with_collision": [0, 1, 1, 0], "episodes_with_obstacle_hit": [1, 0, 0, 0],
               "return": [-1.5, -22.0, -23.0, -34.5], "reward_goal": [-1, -2, -3, -4],
               "reward_comm": [-0.5, 0, 0, -0.5], "reward_obstacle": [0, 0, -10, -30],
               "reward_separation": [0, -20, -10, 0]}


def test_every_eval_metric_from_hand_made_episodes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Each eval.json metric is the mean of its own per-episode series (rates, counts per 1000
    episodes, the share of episodes with an event, the rewards), with its bootstrap interval
    over that series, through ``evaluate`` as through ``summarize``: the episodes' metrics
    are stubbed with hand-made ones, so the means are known exactly."""
    import json

    import flockrl.evaluate as ev

    assert set(HAND_MEANS) == set(EVAL_KEYS)
    ep = {k: torch.tensor(v, dtype=torch.float32) for k, v in HAND_EPISODES.items()}
    seen: dict = {}

    def fake_run_episodes(env, policy, n_episodes, seed=None):  # type: ignore[no-untyped-def]
        seen.update(num_envs=env.num_envs, n_episodes=n_episodes, seed=seed)
        return {k: v.clone() for k, v in ep.items()}

    monkeypatch.setattr(ev, "run_episodes", fake_run_episodes)
    res = evaluate(None, policy="random", episodes=4, seed=77, out=tmp_path / "e.json",
                   env_cfg=FlockingConfig(n_agents=3, n_obstacles=1, max_steps=5))
    assert seen == {"num_envs": 4, "n_episodes": 4, "seed": 77}
    assert (res["episodes"], res["seed"], res["policy"]) == (4, 77, "random")
    assert res.pop("file") == str(tmp_path / "e.json")  # where it went, not in the file
    assert json.loads((tmp_path / "e.json").read_text()) == res
    for k, want in HAND_MEANS.items():
        assert res[k]["mean"] == pytest.approx(want, rel=1e-6), k
        series = torch.tensor(HAND_SERIES[k], dtype=torch.float64)
        assert res[k]["ci95"] == pytest.approx(list(bootstrap_ci(series, seed=77)), rel=1e-6), k
        lo, hi = res[k]["ci95"]
        assert min(HAND_SERIES[k]) <= lo <= want <= hi <= max(HAND_SERIES[k]), k
    assert summarize(ep, seed=77) == {k: res[k] for k in EVAL_KEYS}


def test_episodes_of_a_run_that_ends_on_success_are_evaluated_whole(tmp_path: Path) -> None:
    """terminate_on_success ends training episodes early; evaluation (as validation) runs every
    episode its max_steps and records that it did, instead of refusing."""
    cfg = FlockingConfig(n_agents=3, n_obstacles=1, max_steps=6, terminate_on_success=True)
    res = evaluate(None, policy="baseline", env_cfg=cfg, episodes=3, out=tmp_path / "e.json")
    assert res["env"]["terminate_on_success"] is False and res["episodes"] == 3


def test_random_actions_do_not_reuse_the_worlds_random_numbers() -> None:
    """The random reference was seeded with the evaluation seed, as the env's reset is: its
    first actions, read as (a + 1) / 2, were the very uniforms that placed world 0's goal."""
    from flockrl.config import FlockingConfig
    from flockrl.envs.flocking import FlockingEnv
    from flockrl.evaluate import make_policy

    seed = 10_000
    env = FlockingEnv(FlockingConfig(), num_envs=1)
    obs = env.reset(seed=seed)
    worlds = torch.Generator().manual_seed(seed)
    first_uniforms = torch.rand(64, generator=worlds)  # what the reset's stream starts with
    u = (make_policy("random", env.config, seed=seed)(obs).flatten() + 1) / 2
    near = (u[:, None] - first_uniforms[None, :]).abs() < 1e-6
    assert not near.any(), "random actions repeat the world stream's numbers"
    again = make_policy("random", env.config, seed=seed)(obs)
    assert torch.equal(again, u.mul(2).sub(1).view_as(again))  # still reproducible by seed
