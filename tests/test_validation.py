"""Validation during training: val.csv against an independent evaluation of the same
checkpoints, best.pt is the argmax, training is unchanged by it, and resume keeps both right."""

import json
import math
from pathlib import Path

import pytest
import torch

from flockrl.algos import make_learner
from flockrl.cli import main
from flockrl.evaluate import evaluate
from flockrl.runlog import load_checkpoint, named_checkpoint, read_csv
from flockrl.train import VAL_COLUMNS, Trainer, resolve_config, train

# Validation at every checkpoint (both every 4 episodes), each checkpoint kept: the row at
# episode e can be checked against flockrl evaluate on checkpoints/ep000000e.pt.
VAL = {"val_every": 4, "val_episodes": 6, "val_seed": 777, "keep_checkpoints": True,
       "checkpoint_every": 4}


def _run(tmp_path: Path, tiny_train: dict, tiny_env: dict, **over) -> Path:
    cfg, env = resolve_config(None, {**tiny_train, "episodes": 16, **VAL, **over}, tiny_env)
    train(cfg, env, tmp_path)
    return tmp_path


def _learner_equal(a: dict, b: dict) -> bool:
    return all(torch.equal(p, q) for k in ("actor", "critic")
               for p, q in zip(a[k].values(), b[k].values(), strict=True))


def test_val_rows_match_an_evaluation_of_the_same_checkpoint(tmp_path: Path, tiny_train: dict,
                                                             tiny_env: dict) -> None:
    run = _run(tmp_path, tiny_train, tiny_env)
    val = read_csv(run / "val.csv")
    assert list(val) == VAL_COLUMNS
    assert val["episode"] == [4.0, 8.0, 12.0, 16.0]
    for i, ep in enumerate(val["episode"]):
        res = evaluate(run, episodes=6, seed=777, num_envs=6,
                       checkpoint=run / "checkpoints" / f"ep{int(ep):07d}.pt")
        assert val["success"][i] == pytest.approx(res["success_rate"]["mean"], abs=1e-6)
        assert val["in_formation"][i] == pytest.approx(res["in_formation_rate"]["mean"], abs=1e-6)
        assert val["reward_total"][i] == pytest.approx(res["return"]["mean"], rel=1e-5)
        assert val["collisions"][i] == pytest.approx(res["collisions_per_1000"]["mean"] / 1000, rel=1e-5)
        assert val["final_slot_distance"][i] == pytest.approx(res["final_slot_distance"]["mean"], rel=1e-5)


@pytest.mark.parametrize("metric", ["reward_total", "success"])
def test_best_is_the_first_validation_with_the_highest_score(tmp_path: Path, tiny_train: dict,
                                                             tiny_env: dict, metric: str) -> None:
    run = _run(tmp_path, tiny_train, tiny_env, best_metric=metric)
    val = read_csv(run / "val.csv")
    scores = [(val[metric][i], val["reward_total"][i]) for i in range(len(val["episode"]))]
    top = max(range(len(scores)), key=lambda i: (scores[i], -i))  # ties: the earlier one
    best = load_checkpoint(run / "checkpoints" / "best.pt")
    assert best["best"]["episode"] == val["episode"][top]
    assert best["best"]["score"] == pytest.approx(list(scores[top]))
    # a new best only where the score beat every earlier one
    assert val["best"] == [float(all(scores[i] > s for s in scores[:i])) for i in range(len(scores))]
    kept = load_checkpoint(run / "checkpoints" / f"ep{int(val['episode'][top]):07d}.pt")
    assert _learner_equal(best["learner"], kept["learner"])


def test_validating_does_not_change_training(tmp_path: Path, tiny_train: dict, tiny_env: dict) -> None:
    on = _run(tmp_path / "on", tiny_train, tiny_env)
    off = _run(tmp_path / "off", tiny_train, tiny_env, val_episodes=0)
    assert not (off / "val.csv").exists() and not (off / "checkpoints" / "best.pt").exists()
    for name in ("metrics.csv", "updates.csv", "bias.csv"):
        assert (on / name).read_text() == (off / name).read_text(), name
    assert _learner_equal(load_checkpoint(on / "checkpoints" / "final.pt")["learner"],
                          load_checkpoint(off / "checkpoints" / "final.pt")["learner"])


def test_default_schedule_validates_twenty_times_and_the_final_policy(tmp_path: Path,
                                                                      tiny_train: dict,
                                                                      tiny_env: dict) -> None:
    # 42 episodes in steps of 4 worlds: every 42 // 20 = 2 episodes asked, so at every step
    # (once each), and the run ends at 42, which is not a step of 4: validated at the end too.
    cfg, env = resolve_config(None, {**tiny_train, "episodes": 42, "val_episodes": 2}, tiny_env)
    train(cfg, env, tmp_path)
    eps = read_csv(tmp_path / "val.csv")["episode"]
    assert eps == [float(e) for e in range(4, 41, 4)] + [42.0]


def test_killed_run_resumes_with_each_validation_once_and_the_best_kept(tmp_path: Path,
                                                                        tiny_train: dict,
                                                                        tiny_env: dict) -> None:
    over = {**tiny_train, "episodes": 16, **VAL, "keep_checkpoints": False, "checkpoint_every": 8,
            "best_metric": "reward_total"}
    cfg, env = resolve_config(None, over, tiny_env)
    t = Trainer(cfg, env, tmp_path)
    while t.episodes < 8:
        t.step()
        if t.episodes >= t.next_val:
            t.validate()
            t.next_val += t.val_every
    t.save("latest")  # checkpoint at 8, validations at 4 and 8
    while t.episodes < 12:  # the validation at 12 reaches the disk, then a SIGKILL
        t.step()
    t.validate()
    t.val_log.flush()
    best_before = load_checkpoint(tmp_path / "checkpoints" / "best.pt")["best"]
    del t
    assert read_csv(tmp_path / "val.csv")["episode"] == [4.0, 8.0, 12.0]
    train(cfg, env, tmp_path, resume=True)
    val = read_csv(tmp_path / "val.csv")
    assert val["episode"] == [4.0, 8.0, 12.0, 16.0], "every validation exactly once"
    best = load_checkpoint(tmp_path / "checkpoints" / "best.pt")["best"]
    # the resumed run compared its validations with best.pt's record, which may come from the
    # cut-off timeline: the best.pt it leaves is never worse than that
    assert best["score"] >= best_before["score"]
    assert all(math.isfinite(v) for v in val["reward_total"])


def test_named_checkpoints_and_the_cli(tmp_path: Path, tiny_train: dict, tiny_env: dict,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    run = _run(tmp_path / "run", tiny_train, tiny_env)
    assert named_checkpoint(run, "best") == run / "checkpoints" / "best.pt"
    assert named_checkpoint(run, "ep0000008") == run / "checkpoints" / "ep0000008.pt"
    assert named_checkpoint(run, "other/best.pt") == Path("other/best.pt")
    out = tmp_path / "best.json"
    assert main(["evaluate", str(run), "--checkpoint", "best", "--episodes", "4", "--out", str(out)]) == 0
    assert out.is_file() and "best.pt" in out.read_text()
    assert main(["evaluate", str(run), "--checkpoint", "best", "--episodes", "4"]) == 0
    assert json.loads((run / "eval_best.json").read_text())["checkpoint"].endswith("best.pt")
    before = sorted(run.glob("*.json"))
    assert main(["evaluate", str(run), "--checkpoint", "ep0000008", "--episodes", "4"]) == 0
    assert sorted(run.glob("*.json")) == before  # other checkpoints: only where --out says
    assert main(["evaluate", str(run), "--checkpoint", "nope", "--episodes", "4"]) == 2
    assert "nope.pt" in capsys.readouterr().err
    assert main(["render", str(run), "--checkpoint", "best", "--out", str(tmp_path / "b.gif")]) == 0
    assert (tmp_path / "b.gif").stat().st_size > 0
    assert main(["render", "--policy", "baseline", "--checkpoint", "best",
                 "--out", str(tmp_path / "c.gif")]) == 2
    assert "applies to a learned policy" in capsys.readouterr().err


def test_bad_validation_options_name_the_field() -> None:
    with pytest.raises(ValueError, match="TrainConfig.best_metric"):
        resolve_config(None, {"best_metric": "collisions"})
    with pytest.raises(ValueError, match="TrainConfig.val_episodes"):
        resolve_config(None, {"val_episodes": -1})


def test_a_copy_of_a_run_resumes_from_a_checkpoint_without_validation_counters(
        tmp_path: Path, tiny_train: dict, tiny_env: dict) -> None:
    """Runs checkpointed before validation existed resume with it (next multiple of val_every)."""
    cfg, env = resolve_config(None, {**tiny_train, "episodes": 16, **VAL, "keep_checkpoints": False},
                              tiny_env)
    t = Trainer(cfg, env, tmp_path / "a")
    while t.episodes < 8:
        t.step()
    payload = t._payload()
    assert "next_val" not in payload["counters"]  # derived from the episodes on resume
    del payload["counters"]["last_val"]
    from flockrl.runlog import save_checkpoint

    save_checkpoint(tmp_path / "a" / "checkpoints" / "latest.pt", payload)
    assert not (tmp_path / "a" / "checkpoints" / "best.pt").exists()  # step() alone validates nothing
    (tmp_path / "a" / "val.csv").unlink()
    t.close()
    r = Trainer(cfg, env, tmp_path / "a", resume=True)
    assert r.next_val == 12 and r.best is None


def test_report_draws_the_validation_curves(tmp_path: Path, tiny_train: dict, tiny_env: dict) -> None:
    from flockrl.report import make_report

    on = _run(tmp_path / "on", tiny_train, tiny_env)
    off = _run(tmp_path / "off", tiny_train, tiny_env, val_episodes=0)
    md = make_report([on], tmp_path / "rep", episodes=4, gifs=False).read_text()
    assert (tmp_path / "rep" / "validation.png").stat().st_size > 1000
    assert "## Validation during training" in md and "![validation](validation.png)" in md
    # validating or not is bookkeeping, not another experiment: the two runs form one group
    md = make_report([on, off], tmp_path / "rep2", episodes=4, gifs=False).read_text()
    assert md.count("| MATD3 | matd3 | 0 |") == 2
    md = make_report([off], tmp_path / "rep3", episodes=4, gifs=False).read_text()
    assert "Validation during training" not in md and not (tmp_path / "rep3" / "validation.png").exists()


def test_status_names_the_validation_kept_as_best(tmp_path: Path, tiny_train: dict,
                                                  tiny_env: dict) -> None:
    from flockrl.status import format_status, run_status

    run = _run(tmp_path, tiny_train, tiny_env, best_metric="reward_total")
    best = load_checkpoint(run / "checkpoints" / "best.pt")["best"]
    row = run_status(run)
    assert row["best_metric"] == "reward_total" and row["best_episode"] == best["episode"]
    assert row["best_value"] == pytest.approx(best["score"][0])
    assert f"reward_total {best['score'][0]:.3g} at {best['episode']}" in format_status([row])


def test_train_command_names_best_pt_and_flags_reach_the_config(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]
                                                                 ) -> None:
    out = tmp_path / "run"
    args = ["train", "--episodes", "8", "--num-envs", "4", "--batch-size", "16", "--buffer-size",
            "500", "--learning-starts", "40", "--train-every", "10", "--no-progress",
            "--no-tensorboard", "--num-units", "16", "--agents", "3", "--obstacles", "2",
            "--max-steps", "10", "--val-every", "4", "--val-episodes", "3", "--best-metric",
            "in_formation", "--out", str(out)]
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "best.pt: in_formation" in err and f"flockrl evaluate {out} --checkpoint best" in err
    assert read_csv(out / "val.csv")["episode"] == [4.0, 8.0]
    with pytest.raises(SystemExit):  # argparse's choices, from the Literal
        main([*args[:-2], "--best-metric", "collisions", "--out", str(tmp_path / "bad")])
    assert "invalid choice: 'collisions'" in capsys.readouterr().err


def test_a_pettingzoo_run_validates_its_return_and_trains_the_same(tmp_path: Path,
                                                                   tiny_train: dict) -> None:
    over = {**tiny_train, "episodes": 12, "env": "flockrl.envs:parallel_env",
            "env_kwargs": {"n_agents": 2, "n_obstacles": 0, "max_steps": 10},
            "val_every": 4, "val_episodes": 3}
    on, off = tmp_path / "on", tmp_path / "off"
    train(*resolve_config(None, over), on)
    train(*resolve_config(None, {**over, "val_episodes": 0}), off)
    assert (on / "metrics.csv").read_text() == (off / "metrics.csv").read_text()
    val = read_csv(on / "val.csv")
    assert val["episode"] == [4.0, 8.0, 12.0]
    assert all(math.isfinite(v) for v in val["reward_total"])
    assert all(math.isnan(v) for v in val["success"])  # only the return is known there
    best = load_checkpoint(on / "checkpoints" / "best.pt")["best"]
    top = max(range(3), key=lambda i: (val["reward_total"][i], -i))
    assert best["episode"] == val["episode"][top]
    # oracle for the last row (the final policy): its three episodes run by hand, one plain
    # ParallelEnv per world, seeded as the validation's vector env seeds its worlds
    from pz_oracle import hand_returns

    from flockrl.evaluate import restore_learner
    from flockrl.run_config import learner_overrides, load_run_config

    cfg, _ = load_run_config(on)
    learner = make_learner(cfg.algo, 2, 6 + 2 * 1, 2, "cpu", **learner_overrides(cfg))
    restore_learner(learner, on, on / "checkpoints" / "final.pt")
    returns = hand_returns(learner.act, over["env_kwargs"], range(cfg.val_seed, cfg.val_seed + 3))
    assert val["reward_total"][-1] == pytest.approx(float(returns.mean()), rel=1e-5)


def test_best_pt_leaves_the_replay_buffer_out(tmp_path: Path, tiny_train: dict, tiny_env: dict) -> None:
    run = _run(tmp_path, tiny_train, tiny_env, checkpoint_buffer=True, keep_checkpoints=False)
    assert "buffer" in load_checkpoint(run / "checkpoints" / "latest.pt")
    assert "buffer" not in load_checkpoint(run / "checkpoints" / "best.pt")


def test_status_of_a_pettingzoo_run_shows_the_best_return(tmp_path: Path, tiny_train: dict) -> None:
    from flockrl.status import format_status, run_status

    over = {**tiny_train, "episodes": 8, "env": "flockrl.envs:parallel_env",
            "env_kwargs": {"n_agents": 2, "n_obstacles": 0, "max_steps": 10}, "val_episodes": 2}
    train(*resolve_config(None, over), tmp_path)
    row = run_status(tmp_path)
    assert row["best_metric"] == "reward_total" and math.isfinite(row["best_value"])
    assert "nan" not in format_status([row])
