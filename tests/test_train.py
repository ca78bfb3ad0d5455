"""Training loop: logs, checkpoints, resume after a kill, determinism, the generic env path."""

import csv
import dataclasses
import json
import math
import shutil
from pathlib import Path

import pytest
import torch
import yaml

from flockrl.runlog import load_checkpoint, read_csv, save_checkpoint
from flockrl.train import METRIC_COLUMNS, TrainConfig, Trainer, per_beta, resolve_config, train

TINY = {"episodes": 24, "num_envs": 4, "batch_size": 32, "buffer_size": 2000, "learning_starts": 200,
        "train_every": 20, "checkpoint_every": 8, "log_updates_every": 2, "bias_every": 12,
        "bias_worlds": 2, "progress": False, "tensorboard": False, "num_units": 16}
TINY_ENV = {"n_agents": 3, "n_obstacles": 2, "max_steps": 10}


def _cfg(**over):
    return resolve_config(None, {**TINY, **over}, TINY_ENV)


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def test_run_folder_layout_and_logs(tmp_path: Path) -> None:
    cfg, env = _cfg(tensorboard=True)
    train(cfg, env, tmp_path)
    for name in ("config.yaml", "metrics.csv", "updates.csv", "bias.csv", "checkpoints/final.pt",
                 "checkpoints/latest.pt"):
        assert (tmp_path / name).exists(), name
    assert any((tmp_path / "tb").iterdir())
    rows = _rows(tmp_path / "metrics.csv")
    assert list(rows[0]) == METRIC_COLUMNS
    assert [int(r["episode"]) for r in rows] == list(range(1, 25))
    # rewards are summed over the episode: parts add up to the total
    for r in rows:
        parts = sum(float(r[f"reward_{p}"]) for p in ("goal", "comm", "obstacle", "separation"))
        assert parts == pytest.approx(float(r["reward_total"]), rel=1e-4, abs=1e-3)
    upd = read_csv(tmp_path / "updates.csv")
    assert len(upd["update"]) > 0 and "q_mean_2" in upd
    bias = read_csv(tmp_path / "bias.csv")
    assert bias["episode"] == [12.0, 24.0]
    assert all(math.isfinite(v) for v in bias["bias_0"])
    ck = load_checkpoint(tmp_path / "checkpoints" / "final.pt")
    assert ck["counters"]["episodes"] == 24


def test_resume_gives_the_same_next_update(tmp_path: Path) -> None:
    cfg, env = _cfg(checkpoint_buffer=True, episodes=40)
    a = Trainer(cfg, env, tmp_path / "a")
    while a.episodes < 24:
        a.step()
    a.save("latest")
    shutil.copytree(tmp_path / "a", tmp_path / "b")  # what a fresh process finds on disk
    b = Trainer(cfg, env, tmp_path / "b", resume=True)
    start = a.updates
    assert b.updates == start and start > 0
    while a.updates < start + 3:
        a.step()
    while b.updates < start + 3:
        b.step()
    sa, sb = a.learner.state_dict(), b.learner.state_dict()
    for k in ("actor", "critic"):
        for (n1, p1), (_, p2) in zip(sa[k].items(), sb[k].items(), strict=True):
            assert torch.equal(p1, p2), (k, n1)
    assert torch.equal(a.obs, b.obs)
    # system.json: one entry per start, the resume's at the episode it continued from
    starts = json.loads((tmp_path / "b" / "system.json").read_text())
    assert [s["episode"] for s in starts] == [0, 24]
    assert starts[1]["torch"] == torch.__version__ and starts[1]["device"] == "cpu"
    assert starts[1]["kernels"]["narrow_layers"] in ("bmm", "transposed")
    assert starts[1]["kernels"]["fp32_matmul_route"] in ("default", "onednn")
    assert starts[1]["kernels"] == b.learner.kernels.as_dict()  # what the learner really uses


def test_system_json_survives_an_unreadable_file(tmp_path: Path) -> None:
    from flockrl.machine import machine_info, record_start

    path = tmp_path / "system.json"
    path.write_text('[{"episode": 0')  # cut off
    starts = record_start(path, 5, machine_info("cpu", "bf16"))
    assert [s["episode"] for s in starts] == [5] and json.loads(path.read_text()) == starts
    assert (tmp_path / "system.json.corrupt").read_text() == '[{"episode": 0'
    assert starts[0]["kernels"]["bf16"] in ("onednn-switch", "autocast", "autocast-emulated")
    assert "fp32_matmul_route" in starts[0]["kernels"]
    assert [s["episode"] for s in record_start(path, 9, machine_info("cpu", "fp32"))] == [5, 9]


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_system_json_names_the_source_commit_and_whether_it_was_edited(tmp_path: Path) -> None:
    """Oracle: a git repository made here. Tracked and clean: its HEAD, not dirty; an edited
    tracked file: dirty; a package git does not track (a wheel, even inside a checkout): None."""
    import subprocess

    from flockrl.machine import source_revision

    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True,
                              text=True).stdout.strip()

    pkg = tmp_path / "src" / "pkg"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("x = 1\n")
    git("init", "-q")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "one")
    assert source_revision(pkg) == {"commit": git("rev-parse", "HEAD"), "dirty": False}
    (tmp_path / "notes.txt").write_text("untracked, outside the package\n")
    assert source_revision(pkg)["dirty"] is False
    git("add", "notes.txt")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "two")
    (tmp_path / "notes.txt").write_text("tracked and edited, outside the package\n")
    assert source_revision(pkg) == {"commit": git("rev-parse", "HEAD"), "dirty": False}
    (pkg / "__init__.py").write_text("x = 2\n")
    assert source_revision(pkg)["dirty"] is True
    other = tmp_path / "venv" / "site-packages" / "pkg"
    other.mkdir(parents=True)
    (other / "__init__.py").write_text("x = 1\n")
    assert source_revision(other) is None
    assert source_revision(tmp_path.parent / "nowhere-at-all") is None
    from flockrl.machine import machine_info

    assert machine_info("cpu")["source"] == source_revision()  # what system.json records


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_the_learner_and_system_json_follow_one_kernel_rule(precision: str, monkeypatch) -> None:
    from flockrl.algos import make_learner
    from flockrl.machine import machine_info
    from flockrl.nets import bf16_matmuls_available, native_bf16, update_kernels

    monkeypatch.setenv("FLOCKRL_NARROW_MATMUL", "bmm")
    learner = make_learner("matd3", 2, 6, 2, "cpu", precision=precision)
    kernels = update_kernels("cpu", precision)
    assert learner.kernels == kernels and machine_info("cpu", precision)["kernels"] == kernels.as_dict()
    assert kernels.narrow_layers == "bmm"
    cpu = torch.device("cpu")
    if precision == "fp32":
        assert kernels.bf16 is None and kernels.fp32_matmul_route in ("default", "onednn")
        assert learner._onednn_fp32 == (kernels.fp32_matmul_route == "onednn")
    else:
        assert kernels.fp32_matmul_route == "default" and not learner._onednn_fp32
        expected = ("onednn-switch" if bf16_matmuls_available(cpu)
                    else "autocast" if native_bf16(cpu) else "autocast-emulated")
        assert kernels.bf16 == expected and learner._bf16_matmuls == (expected == "onednn-switch")
    assert update_kernels("cuda", precision).narrow_layers is None  # no CPU kernels off the CPU


def test_a_bad_kernel_variable_fails_before_the_run_folder_exists(tmp_path: Path,
                                                                   monkeypatch) -> None:
    monkeypatch.setenv("FLOCKRL_NARROW_MATMUL", "fastest")
    cfg, env = _cfg()
    with pytest.raises(ValueError, match="FLOCKRL_NARROW_MATMUL='fastest'"):
        Trainer(cfg, env, tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_the_buffer_stores_each_step_as_the_env_returned_it(tmp_path: Path) -> None:
    """Oracle: the env's own step results. Each step adds (obs before the step, the actions,
    the rewards, the observation *before* any reset, terminated per agent) in world order; a
    time limit is stored as not terminal (bootstrapped through), and the trainer moves on to
    the post-reset observation."""
    cfg, env = resolve_config(None, {**TINY, "learning_starts": TINY["buffer_size"]},
                              {**TINY_ENV, "max_steps": 5, "terminate_on_success": False})
    t = Trainer(cfg, env, tmp_path)
    seen = []
    real = t.env.step

    def spy(actions: torch.Tensor):
        out = real(actions)
        seen.append((t.obs.clone(), actions.clone(), *(x.clone() for x in out[:4]),
                     out[4]["final_obs"].clone()))
        return out

    t.env.step = spy
    for _ in range(7):
        t.step()
        assert torch.equal(t.obs, seen[-1][2])  # the next step starts from what the env returned
    w, n = cfg.num_envs, env.n_agents
    truncations = 0
    for k, (obs, act, nxt, rew, term, trunc, final) in enumerate(seen):
        rows = slice(k * w, (k + 1) * w)
        assert torch.equal(t.buffer.obs[rows], obs)
        assert torch.equal(t.buffer.actions[rows], act)
        assert torch.equal(t.buffer.rewards[rows], rew)
        assert torch.equal(t.buffer.next_obs[rows], final)
        assert torch.equal(t.buffer.terminated[rows], term[:, None].float().expand(w, n))
        if trunc.any():
            truncations += 1
            assert not t.buffer.terminated[rows][trunc].any(), "a time limit is not terminal"
            assert not torch.equal(final[trunc], nxt[trunc]), "the pre-reset obs, not the new one"
        else:
            assert torch.equal(final, nxt)
    assert truncations == 1 and t.buffer.size == 7 * w  # step 5 ends every episode


def test_updates_follow_the_schedule_and_write_their_priorities_back(tmp_path: Path) -> None:
    """One update per ``train_every`` transitions once the buffer holds ``learning_starts``
    (the remainder carried over), each agent's sampled leaves set to (|TD| + eps)^alpha from
    that update's TD errors, and beta annealed linearly from beta0 to 1 over the episodes,
    the annealed value being the one each update samples its batch with."""
    cfg, env = _cfg(episodes=40, learning_starts=30, train_every=6, batch_size=16)
    t = Trainer(cfg, env, tmp_path)
    calls = []
    real = t.buffer.update_priorities

    def spy(indices: torch.Tensor, td_abs: torch.Tensor) -> None:
        calls.append((indices.clone(), td_abs.clone()))
        real(indices, td_abs)

    t.buffer.update_priorities = spy
    samples = []  # (beta passed to sample, the trainer's annealed beta at that moment)
    real_sample = t.buffer.sample

    def sample_spy(batch_size: int, beta: float = 0.4, generator=None):
        samples.append((beta, t._beta()))
        return real_sample(batch_size, beta, generator)

    t.buffer.sample = sample_spy
    paid = 0
    for _ in range(20):
        t.step()
        paid += t.buffer.size >= 30  # 4 worlds: from the 8th step on
        assert t.updates == len(calls) == len(samples) == (cfg.num_envs * paid) // 6
    assert t.updates == 8  # 13 paid steps of 4 worlds: 52 // 6
    for beta, annealed in samples:
        assert beta == annealed
    # episodes end during the run (10 steps each), so beta grows: 0 then 4 episodes done
    assert len({beta for beta, _ in samples}) >= 2
    assert samples[0][0] == pytest.approx(cfg.per_beta0) and samples[-1][0] > cfg.per_beta0
    for indices, td in calls[-1:]:
        for i in range(env.n_agents):
            last = dict(zip(indices[i].tolist(), td[i].double().tolist(), strict=True))  # last write wins
            for j, v in last.items():
                assert t.buffer.tree.leaves()[i, j].item() == pytest.approx(
                    (abs(v) + cfg.per_eps) ** cfg.per_alpha, rel=1e-9)
    beta0 = cfg.per_beta0
    for episodes, beta in ((0, beta0), (20, (1 + beta0) / 2), (40, 1.0), (50, 1.0)):
        t.episodes = episodes
        assert t._beta() == pytest.approx(beta)


def test_a_run_killed_between_checkpoints_logs_what_an_uninterrupted_one_does(tmp_path: Path) -> None:
    """Oracle: the same run never interrupted. Killed four episodes past its last checkpoint
    (those rows already on disk), then resumed, it writes byte-identical metrics.csv,
    updates.csv and bias.csv: every logged value, not just the episode numbers. Half the
    worlds start 4 steps into their episode, so each checkpoint holds episodes in progress
    (their running sums and zone flags must survive the restart)."""
    # an update every step, each logged: the updates after a checkpoint and before the next
    # episode ends carry the checkpoint's episode number
    cfg, env = _cfg(checkpoint_buffer=True, tensorboard=True, learning_starts=40, train_every=4,
                    log_updates_every=1)

    def trainer(name: str) -> Trainer:
        t = Trainer(cfg, env, tmp_path / name)
        t.env.state.step[::2] = 4
        return t

    trainer("a").run()

    class Killed(Exception):
        pass

    b = trainer("b")
    real = b.step

    def step() -> None:
        real()
        if b.episodes >= 20:  # checkpoints at 8 and 16
            for log in (b.metrics, b.update_log):
                log.flush()
            b.tb.flush()
            raise Killed

    b.step = step
    with pytest.raises(Killed):
        b.run()
    assert len(_rows(tmp_path / "b" / "metrics.csv")) >= 20
    # the killed process logged updates after the checkpoint at its episode number
    ck = load_checkpoint(tmp_path / "b" / "checkpoints" / "latest.pt")["counters"]
    after = [r for r in _rows(tmp_path / "b" / "updates.csv") if int(r["update"]) > ck["updates"]]
    assert any(int(r["episode"]) == ck["episodes"] for r in after)
    del b
    train(cfg, env, tmp_path / "b", resume=True)
    for name in ("metrics.csv", "updates.csv", "bias.csv"):
        assert (tmp_path / "b" / name).read_bytes() == (tmp_path / "a" / name).read_bytes(), name
    # TensorBoard: the resume purges what the killed process logged after the checkpoint, so
    # every tag reads back as the uninterrupted run's series, no step twice
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    def scalars(run: str) -> dict[str, list[tuple[int, float]]]:
        acc = EventAccumulator(str(tmp_path / run / "tb"), size_guidance={"scalars": 0})
        acc.Reload()
        return {tag: [(e.step, "nan" if math.isnan(e.value) else e.value) for e in acc.Scalars(tag)]
                for tag in acc.Tags()["scalars"]}

    a, b = scalars("a"), scalars("b")
    assert sorted(a) == sorted(b) and any(t.startswith("train/") for t in a)
    for tag in a:
        assert b[tag] == a[tag], tag


def test_killed_run_resumes_without_duplicates(tmp_path: Path) -> None:
    cfg, env = _cfg()
    t = Trainer(cfg, env, tmp_path)
    while t.episodes < 12:
        t.step()
    t.save("latest")  # checkpoint at 12 episodes
    while t.episodes < 20:  # rows 13..20 reach the file, then a SIGKILL
        t.step()
    t.metrics.flush()
    del t
    assert len(_rows(tmp_path / "metrics.csv")) == 20
    train(cfg, env, tmp_path, resume=True)
    eps = [int(r["episode"]) for r in _rows(tmp_path / "metrics.csv")]
    assert eps == list(range(1, 25)), "every episode exactly once"


def test_per_beta_anneals_from_its_start_to_one() -> None:
    """Oracle: the schedule written out. A run's own start (0, beta0) is the linear anneal over
    its episodes; an extension's start (e, beta there) goes on from there, never back down."""
    assert per_beta(0, 40, (0, 0.4)) == pytest.approx(0.4)
    assert per_beta(10, 40, (0, 0.4)) == pytest.approx(0.55)
    assert per_beta(40, 40, (0, 0.4)) == per_beta(60, 40, (0, 0.4)) == 1.0
    assert per_beta(12, 40, (12, 0.7)) == pytest.approx(0.7)
    assert per_beta(26, 40, (12, 0.7)) == pytest.approx(0.85)
    assert per_beta(30, 50, (24, 1.0)) == 1.0  # a finished run's beta stays 1


def test_a_finished_run_extended_logs_every_episode_once_and_keeps_its_old_final(tmp_path: Path) -> None:
    """A run of 24 episodes, finished, then resumed with episodes=40: it goes on from its
    checkpoint (the same learner and counters), writes episodes 25..40 after the first 24 and
    nothing twice, keeps the old final policy as ep0000024.pt, and anneals beta on from 1 (where
    the 24-episode run ended) rather than back to 0.76 (24 of 40 from 0.4)."""
    cfg, env = _cfg(checkpoint_buffer=True)
    train(cfg, env, tmp_path)
    old = load_checkpoint(tmp_path / "checkpoints" / "final.pt")
    longer = dataclasses.replace(cfg, episodes=40)
    t = Trainer(longer, env, tmp_path, resume=True)
    assert (t.episodes, t.updates) == (24, old["counters"]["updates"])
    assert t.beta_from == (24, 1.0) and t._beta() == 1.0
    assert not (tmp_path / "checkpoints" / "final.pt").exists()  # until the longer run ends
    kept = load_checkpoint(tmp_path / "checkpoints" / "ep0000024.pt")
    for (n, p1), p2 in zip(kept["learner"]["actor"].items(), old["learner"]["actor"].values(), strict=True):
        assert torch.equal(p1, p2), n
    # the new schedule is on disk before config.yaml says it: a kill now resumes the extension
    assert load_checkpoint(tmp_path / "checkpoints" / "latest.pt")["counters"]["beta_from"] == [24, 1.0]
    t.close()
    again = Trainer(longer, env, tmp_path, resume=True)
    assert again.beta_from == (24, 1.0)
    again.run()
    eps = [int(r["episode"]) for r in _rows(tmp_path / "metrics.csv")]
    assert eps == list(range(1, 41)), "every episode exactly once"
    ck = load_checkpoint(tmp_path / "checkpoints" / "final.pt")
    assert ck["counters"]["episodes"] == 40 and ck["counters"]["schedule_episodes"] == 40
    assert ck["counters"]["updates"] > old["counters"]["updates"]
    assert yaml.safe_load((tmp_path / "config.yaml").read_text())["train"]["episodes"] == 40
    starts = json.loads((tmp_path / "system.json").read_text())
    assert [s["episode"] for s in starts] == [0, 24, 24]


def test_an_unfinished_run_extended_goes_on_from_its_beta(tmp_path: Path) -> None:
    """Killed at 12 of 24 episodes (beta 0.7), resumed for 40: beta goes from 0.7 at 12 to 1
    at 40. A checkpoint from before checkpoints recorded their schedule takes config.yaml's."""
    cfg, env = _cfg()
    t = Trainer(cfg, env, tmp_path)
    while t.episodes < 12:
        t.step()
    beta_then = t._beta()
    assert beta_then == pytest.approx(0.4 + 0.6 * t.episodes / 24)
    t.save("latest")
    t.close()
    path = tmp_path / "checkpoints" / "latest.pt"
    ck = load_checkpoint(path)
    for key in ("schedule_episodes", "beta_from"):  # as an older flockrl wrote it
        del ck["counters"][key]
    save_checkpoint(path, ck)
    same = Trainer(cfg, env, tmp_path, resume=True)  # the same length: a plain resume
    assert same.beta_from == (0, cfg.per_beta0) and same._beta() == pytest.approx(beta_then)
    same.close()
    longer = Trainer(dataclasses.replace(cfg, episodes=40), env, tmp_path, resume=True)
    e = longer.episodes
    assert longer.beta_from == (e, pytest.approx(beta_then))
    longer.episodes = (e + 40) // 2
    assert longer._beta() == pytest.approx(beta_then + (1 - beta_then) * ((e + 40) // 2 - e) / (40 - e))
    longer.close()


def test_an_extension_to_no_more_episodes_than_trained_changes_nothing(tmp_path: Path) -> None:
    cfg, env = _cfg()
    train(cfg, env, tmp_path)
    before = (tmp_path / "config.yaml").read_text()
    with pytest.raises(ValueError, match=r"TrainConfig.episodes: 20, but the run has trained 24 "
                                         r"episodes already \(of the 24"):
        Trainer(dataclasses.replace(cfg, episodes=20), env, tmp_path, resume=True)
    assert (tmp_path / "config.yaml").read_text() == before
    assert (tmp_path / "checkpoints" / "final.pt").is_file()


def test_determinism_under_seed(tmp_path: Path) -> None:
    cfg, env = _cfg(episodes=12)
    train(cfg, env, tmp_path / "x")
    train(cfg, env, tmp_path / "y")
    assert (tmp_path / "x" / "metrics.csv").read_text() == (tmp_path / "y" / "metrics.csv").read_text()
    cfg2, _ = _cfg(episodes=12, seed=1)
    train(cfg2, env, tmp_path / "z")
    assert (tmp_path / "x" / "metrics.csv").read_text() != (tmp_path / "z" / "metrics.csv").read_text()


def test_nonfinite_loss_stops_with_clear_message(tmp_path: Path) -> None:
    cfg, env = _cfg(lr_critic=1e30, lr_actor=1e30, grad_clip=1e30, episodes=200)
    with pytest.raises(FloatingPointError, match="last good checkpoint"):
        train(cfg, env, tmp_path)


def test_bad_options_name_the_field() -> None:
    with pytest.raises(ValueError, match="batch_size"):
        _cfg(batch_size=0)
    with pytest.raises(ValueError, match="bogus"):
        resolve_config(None, {"bogus": 1})
    with pytest.raises(ValueError, match="preset"):
        resolve_config("nope")


def test_the_literal_fields_list_what_the_code_takes() -> None:
    """TrainConfig's Literal annotations are what the field type check refuses by: they must
    name every precision the learner has and every metric best.pt can be chosen by."""
    import typing

    from flockrl.algos.matd3 import PRECISIONS
    from flockrl.train import BEST_METRICS

    hints = typing.get_type_hints(TrainConfig)
    assert typing.get_args(hints["precision"]) == tuple(PRECISIONS)
    assert typing.get_args(hints["best_metric"]) == BEST_METRICS
    with pytest.raises(ValueError, match=r"TrainConfig.precision: must be one of \['fp32', 'bf16'\]"):
        _cfg(precision="fp16")
    with pytest.raises(ValueError, match="TrainConfig.best_metric: must be one of"):
        _cfg(best_metric="return")


def test_a_run_that_could_never_learn_is_refused_before_its_folder_exists(tmp_path: Path) -> None:
    """buffer.size stops at buffer_size, so learning_starts above it would act at random for
    the whole run: refused, naming the field, whether set or the default (batch x episode)."""
    with pytest.raises(ValueError, match=r"learning_starts: .* 2001 transitions, more than "
                                         r"buffer_size 2000"):
        _cfg(learning_starts=2001)  # when the config is resolved (a sweep's --dry-run), and
    cfg, env = _cfg(learning_starts=2000)
    with pytest.raises(ValueError, match=r"2560 transitions \(batch_size 256 x episode length 10"):
        # by the trainer, for a config that skipped resolve_config (PettingZoo envs: only there)
        Trainer(dataclasses.replace(cfg, learning_starts=0, batch_size=256), env, tmp_path / "b")
    assert not (tmp_path / "b").exists()
    Trainer(cfg, env, tmp_path / "c")  # at the capacity: fine


def test_a_runs_random_streams_share_no_numbers_with_each_other_or_a_neighbour_seed(
        tmp_path: Path) -> None:
    """Network init, the env's worlds, exploration and replay sampling each draw from a seed of
    their own (flockrl.rng.stream_seed): no two of one run, nor of seeds 0 and 1, start alike
    (with seed, seed + 1, ... run 0's exploration stream was run 1's init and env stream)."""
    from flockrl.algos import make_learner
    from flockrl.envs import FlockingEnv
    from flockrl.rng import stream_seed
    from flockrl.train import learner_overrides

    starts = {}
    for seed in (0, 1):
        cfg, env = _cfg(seed=seed)
        t = Trainer(cfg, env, tmp_path / str(seed))
        # the oracles: each stream built from its own seed, apart from the trainer
        assert torch.equal(t.obs, FlockingEnv(env, cfg.num_envs).reset(seed=stream_seed(seed, "env")))
        torch.manual_seed(stream_seed(seed, "torch"))
        fresh = make_learner(cfg.algo, t.n_agents, t.obs_dim, t.act_dim, "cpu", **learner_overrides(cfg))
        assert all(torch.equal(p, q) for p, q in zip(fresh.actor.parameters(),
                                                    t.learner.actor.parameters(), strict=True))
        for name, gen in (("explore", t.explore_gen), ("sample", t.sample_gen)):
            g = torch.Generator().manual_seed(stream_seed(seed, name))
            assert torch.equal(torch.rand(8, generator=gen), torch.rand(8, generator=g)), name
        for name in ("torch", "env", "explore", "sample"):
            g = torch.Generator().manual_seed(stream_seed(seed, name))
            starts[seed, name] = tuple(torch.rand(8, generator=g).tolist())
    assert len(set(starts.values())) == len(starts) == 8


def test_init_from_draws_this_runs_own_smoothing_noise(tmp_path: Path) -> None:
    """A warm start takes the source's networks but not its target-smoothing stream: two
    stages started from one source with different seeds draw different noise."""
    cfg, env = _cfg()
    train(cfg, env, tmp_path / "src")
    saved = load_checkpoint(tmp_path / "src" / "checkpoints" / "final.pt")["learner"]["noise_rng"]
    states = []
    for seed in (5, 6):
        t = Trainer(_cfg(init_from=str(tmp_path / "src"), seed=seed)[0], env, tmp_path / f"s{seed}")
        states.append(t.learner.noise_generator.get_state())
    assert not torch.equal(states[0], saved) and not torch.equal(states[1], saved)
    assert not torch.equal(states[0], states[1])


def test_trains_on_a_pettingzoo_env(tmp_path: Path) -> None:
    # the env's own arguments go in env_kwargs; the flocking env's options would be unused
    cfg, env = resolve_config(None, {**TINY, "env": "flockrl.envs:parallel_env", "episodes": 12,
                                     "env_kwargs": {"n_agents": 2, "n_obstacles": 0, "max_steps": 10}})
    train(cfg, env, tmp_path)
    rows = _rows(tmp_path / "metrics.csv")
    assert len(rows) == 12 and rows[0]["collisions"] == "nan"
    assert math.isfinite(float(rows[-1]["reward_total"]))
    from flockrl.evaluate import evaluate

    res = evaluate(tmp_path, episodes=2)  # its return (tests/test_pettingzoo_eval.py)
    assert res["episode_length"]["mean"] == 10 and "success_rate" not in res


def test_config_saved_before_a_field_existed_keeps_its_old_behaviour(tmp_path: Path) -> None:
    """A run folder written before ``action_reg`` existed trained without the regulariser:
    loading its config must give 0.0, not today's default, so a resume does not change it."""
    from flockrl.train import TrainConfig, config_to_dict, load_run_config

    cfg, env = _cfg()
    assert TrainConfig().action_reg == 1e-3  # today's default
    data = config_to_dict(cfg, env)
    (tmp_path / "new").mkdir()
    (tmp_path / "new" / "config.yaml").write_text(yaml.safe_dump(data))
    assert load_run_config(tmp_path / "new")[0].action_reg == cfg.action_reg
    del data["train"]["action_reg"]
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "config.yaml").write_text(yaml.safe_dump(data))
    assert load_run_config(tmp_path / "old")[0].action_reg == 0.0


@pytest.mark.parametrize("algo", ["matd3", "maddpg"])
def test_paper_presets_hold_the_papers_hyper_parameters(algo: str) -> None:
    """Tables I/II of the paper, the schedule of openai/maddpg, and 100 collecting worlds."""
    cfg, env = resolve_config(f"paper-{algo}")
    assert cfg.algo == algo and cfg.num_envs == 100
    assert (cfg.episodes, cfg.batch_size, cfg.buffer_size, cfg.train_every) == (300_000, 1024, 1_000_000, 100)
    assert (cfg.lr_actor, cfg.lr_critic, cfg.gamma, cfg.tau, cfg.grad_clip) == (1e-2, 1e-2, 0.95, 0.01, 0.5)
    assert (cfg.per, cfg.per_alpha, cfg.per_beta0, cfg.num_units) == (True, 0.6, 0.4, 64)
    assert (env.n_agents, env.n_obstacles, env.max_steps) == (5, 10, 50)
    # nothing else differs from the defaults, so a flag overrides the preset as documented
    others = {f.name for f in dataclasses.fields(TrainConfig)} - {"algo", "num_envs"}
    assert all(getattr(cfg, k) == getattr(TrainConfig(), k) for k in others)
    assert resolve_config(f"paper-{algo}", {"num_envs": 16})[0].num_envs == 16


@pytest.mark.parametrize("links", [True, False])
def test_a_kept_checkpoint_survives_the_next_save(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                  links: bool) -> None:
    from flockrl.runlog import atomic_write_bytes, keep_copy

    if not links:  # a file system without hard links: the atomic copy is used instead
        def no_link(*_: object) -> None:
            raise OSError("hard links not supported")

        monkeypatch.setattr("os.link", no_link)
    latest, kept = tmp_path / "latest.pt", tmp_path / "ep0000004.pt"
    atomic_write_bytes(latest, b"episode 4")
    keep_copy(latest, kept)
    atomic_write_bytes(latest, b"episode 8")
    assert kept.read_bytes() == b"episode 4" and latest.read_bytes() == b"episode 8"


def test_a_checkpoint_that_fails_to_save_leaves_the_last_one(tmp_path: Path) -> None:
    from flockrl.runlog import load_checkpoint, save_checkpoint

    path = tmp_path / "checkpoints" / "latest.pt"
    save_checkpoint(path, {"episodes": 4, "w": torch.ones(3)})

    class Unsaveable:  # torch.save fails on it half-way through the payload
        def __reduce__(self):
            raise RuntimeError("cannot save this")

    with pytest.raises(RuntimeError, match="cannot save this"):
        save_checkpoint(path, {"episodes": 8, "w": torch.zeros(3), "x": Unsaveable()})
    ck = load_checkpoint(path)
    assert ck["episodes"] == 4 and torch.equal(ck["w"], torch.ones(3))
    assert [p.name for p in path.parent.iterdir()] == ["latest.pt"]  # no temporary file left


def test_compile_env_is_for_the_flocking_world_only() -> None:
    from flockrl.config import FlockingConfig
    from flockrl.train import make_env, validate_train_config

    with pytest.raises(ValueError, match="compile_env"):
        validate_train_config(TrainConfig(compile_env=True, env="mpe2:simple_spread_v4"))
    assert make_env(TrainConfig(compile_env=True, num_envs=2), FlockingConfig()).compiled
    assert not make_env(TrainConfig(num_envs=2), FlockingConfig()).compiled


@pytest.mark.needs_compiler
def test_training_with_the_compiled_env_logs_what_the_eager_one_does(tmp_path: Path) -> None:
    """Before learning starts the actions are the same random draws, so the episodes logged
    with the compiled env match the eager ones up to float32 rounding; after it, the run goes
    on and logs every episode once."""
    runs = {}
    for compiled in (False, True):
        cfg, env = _cfg(compile_env=compiled)
        train(cfg, env, tmp_path / str(compiled))
        runs[compiled] = _rows(tmp_path / str(compiled) / "metrics.csv")
    assert [int(r["episode"]) for r in runs[True]] == list(range(1, 25))
    warmup = TINY["learning_starts"] // (TINY["num_envs"] * TINY_ENV["max_steps"]) * TINY["num_envs"]
    for eager, fused in zip(runs[False][:warmup], runs[True][:warmup], strict=True):
        for col in ("reward_total", "reward_goal", "collisions", "obstacle_hits", "lost_links"):
            assert float(fused[col]) == pytest.approx(float(eager[col]), rel=1e-4, abs=1e-3), col


class _Payload:
    """Pickles as a call of ``os.system``: loading it with full unpickling would run a command."""

    def __reduce__(self):  # the pickle protocol: "call os.system(...)" on load
        import os

        return (os.system, ("echo unpickled > /dev/null",))


def test_checkpoints_are_never_unpickled(tmp_path: Path) -> None:
    """A file holding arbitrary objects, a non-torch file and a truncated one are all refused
    with a message naming the file, without running the pickled call or suggesting to."""
    evil = tmp_path / "evil.pt"
    torch.save({"x": _Payload()}, evil)
    with pytest.raises(ValueError, match="(?i)evil.pt.*refuses to unpickle.*unsupported global") as e:
        load_checkpoint(evil)
    assert "weights_only" not in str(e.value)
    junk = tmp_path / "junk.pt"
    junk.write_text("garbage")
    with pytest.raises(ValueError, match="junk.pt"):
        load_checkpoint(junk)
    good = tmp_path / "good.pt"
    torch.save({"w": torch.ones(3)}, good)
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(good.read_bytes()[:100])
    with pytest.raises(ValueError, match="trunc.pt"):
        load_checkpoint(trunc)
    assert torch.equal(load_checkpoint(good)["w"], torch.ones(3))
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        load_checkpoint(tmp_path / "nope.pt")


def test_init_from_starts_from_another_runs_learner(tmp_path: Path) -> None:
    """A warm start loads the networks (as an oracle: the saved weights), applies this run's
    learning rates, collects with the loaded policy from the first step, and keeps its own
    fresh counters and logs."""
    cfg, env = _cfg()
    train(cfg, env, tmp_path / "stage1")
    saved = load_checkpoint(tmp_path / "stage1" / "checkpoints" / "final.pt")["learner"]
    cfg2, env2 = _cfg(init_from=str(tmp_path / "stage1"), lr_actor=1e-3)
    env2 = dataclasses.replace(env2, penalty_value=1.0)  # another reward: a curriculum's next stage
    t = Trainer(cfg2, env2, tmp_path / "stage2")
    for name, p in t.learner.actor.state_dict().items():
        assert torch.equal(p, saved["actor"][name]), name
    assert [g["lr"] for g in t.learner.actor_optim.param_groups] == [1e-3]
    assert t.episodes == t.updates == 0 and t.buffer.size == 0
    # the learner's own update counter too: the policy delay's phase is this run's
    assert saved["n_updates"] > 0 and t.learner.n_updates == 0
    # the first actions are the loaded policy's (noise-free here), not uniform random ones
    t.cfg = dataclasses.replace(t.cfg, noise_std=0.0)
    assert torch.equal(t._actions(), t.learner.act(t.obs))
    t.run()
    assert [int(r["episode"]) for r in _rows(tmp_path / "stage2" / "metrics.csv")] == list(range(1, 25))
    assert yaml.safe_load((tmp_path / "stage2" / "config.yaml").read_text())["train"]["init_from"] \
        == str(tmp_path / "stage1")


def test_init_from_refuses_what_does_not_fit(tmp_path: Path) -> None:
    cfg, env = _cfg()
    train(cfg, env, tmp_path / "matd3")
    with pytest.raises(FileNotFoundError, match="init_from: no checkpoint at"):
        Trainer(_cfg(init_from=str(tmp_path / "nowhere"))[0], env, tmp_path / "a")
    with pytest.raises(ValueError, match="init_from: .* holds a 'matd3' learner, this run trains 'maddpg'"):
        Trainer(_cfg(init_from=str(tmp_path / "matd3"), algo="maddpg")[0], env, tmp_path / "b")
    more = dataclasses.replace(env, n_obstacles=3)  # another observation size
    with pytest.raises(ValueError, match="init_from: .* does not fit this run's learner"):
        Trainer(_cfg(init_from=str(tmp_path / "matd3"))[0], more, tmp_path / "c")
    assert not any((tmp_path / d).exists() for d in "abc")  # no empty run folders left behind


def test_a_log_written_before_a_column_was_added_resumes_with_it_empty(tmp_path: Path) -> None:
    from flockrl.runlog import CsvLog

    path = tmp_path / "updates.csv"
    path.write_text("update,episode,q_mean_0\n1,4,-3.5\n2,8,-3.0\n3,12,-2.5\n")
    log = CsvLog(path, ["update", "episode", "q_mean_0", "target_spread_0"], "episode", 8)
    log.write([[3, 12, -2.0, 0.25]])
    log.close()
    assert _rows(path) == [
        {"update": "1", "episode": "4", "q_mean_0": "-3.5", "target_spread_0": ""},
        {"update": "2", "episode": "8", "q_mean_0": "-3.0", "target_spread_0": ""},
        {"update": "3", "episode": "12", "q_mean_0": "-2.0", "target_spread_0": "0.25"},
    ]
    with pytest.raises(ValueError, match="differs"):  # a column the new header lacks: refused
        CsvLog(path, ["update", "episode"], "episode", 8)


def test_updates_log_the_target_critics_spread(tmp_path: Path) -> None:
    train(*_cfg(), tmp_path / "matd3")
    train(*_cfg(algo="maddpg"), tmp_path / "maddpg")
    twin = read_csv(tmp_path / "matd3" / "updates.csv")
    one = read_csv(tmp_path / "maddpg" / "updates.csv")
    assert all(v > 0 for v in twin["target_spread_0"])  # two critics disagree somewhere
    assert all(v == 0 for v in one["target_spread_0"])  # one critic: no spread
    from flockrl.report import make_report

    md = make_report([tmp_path / "matd3", tmp_path / "maddpg"], tmp_path / "rep", episodes=2,
                     gifs=False).read_text()
    assert "how far the target critics disagree where the TD target bootstraps" in md
    md = make_report([tmp_path / "maddpg"], tmp_path / "rep1", episodes=2, gifs=False).read_text()
    assert "target critics disagree" not in md  # one critic: no such panel


def _as_if_saved_on_another_device(path: Path) -> None:
    """Replace a checkpoint's generator states by states of another size, as a run trained on
    a GPU leaves them (a CUDA generator's state is 16 bytes, a CPU one's 5056)."""
    ck = load_checkpoint(path)
    foreign = torch.arange(16, dtype=torch.uint8)
    ck["learner"]["noise_rng"] = foreign
    ck["rng"]["explore"], ck["rng"]["sample"] = foreign + 1, foreign + 2
    ck["env"]["generator"] = foreign + 3
    torch.save(ck, path)


def test_a_run_saved_on_another_device_resumes_and_evaluates_here(tmp_path: Path) -> None:
    from flockrl.evaluate import load_learner

    cfg, env = _cfg(checkpoint_buffer=True)
    t = Trainer(cfg, env, tmp_path / "a")
    while t.updates < 2:
        t.step()
    t.save("latest")
    actor = t.learner.actor.state_dict()
    del t
    _as_if_saved_on_another_device(tmp_path / "a" / "checkpoints" / "latest.pt")
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    learner, *_ = load_learner(tmp_path / "a", "latest")  # evaluate, render, export load this way
    for name, p in learner.actor.state_dict().items():
        assert torch.equal(p, actor[name]), name
    # the resumed draws are determined by the checkpoint alone: two resumes agree
    runs = []
    for folder in ("a", "b"):
        with pytest.warns(RuntimeWarning, match="saved on another kind of device"):
            r = Trainer(cfg, env, tmp_path / folder, resume=True)
        for _ in range(12):
            r.step()
        runs.append(r)
        r.close()
    assert runs[0].updates > 2
    assert torch.equal(runs[0].obs, runs[1].obs)
    for (name, p), q in zip(runs[0].learner.critic.state_dict().items(),
                            runs[1].learner.critic.state_dict().values(), strict=True):
        assert torch.equal(p, q), name
    with pytest.warns(RuntimeWarning):
        train(cfg, env, tmp_path / "b", resume=True)
    eps = [int(r["episode"]) for r in _rows(tmp_path / "b" / "metrics.csv")]
    assert eps == list(range(1, 25))
