"""Smoke tests of the benchmark scripts: one tiny repeat each, so they cannot rot.

Timings are never asserted; only that every script runs and reports what it promises.
"""

import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def test_env_throughput_runs(capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    mod = _load("env_throughput")
    monkeypatch.setattr(sys, "argv", ["x", "--num-envs", "1", "8", "--steps", "4", "--repeats", "1",
                                      "--no-peers", "--json"])
    mod.main()
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(res) == {"flockrl/num_envs=1", "flockrl/num_envs=8", "flockrl-pettingzoo"}
    assert all(v > 0 for v in res.values())


def test_update_throughput_runs() -> None:
    mod = _load("update_throughput")
    res = mod.main(["--json", "--batch", "32", "--calls", "2", "--repeats", "1", "--warmup", "0",
                    "--no-buffer", "--no-agilerl", "--train-transitions", "0", "--peak-size", "512"])
    for key in ("matd3_update_ms", "maddpg_update_ms", "peak_gflops", "matd3_update_gflops",
                "agilerl_matd3_learn_ms", "train_env_steps_per_s", "projected_paper_run_min"):
        assert key in res
    assert res["matd3_update_ms"] > 0 and res["agilerl_matd3_learn_ms"] is None
    # bf16 is timed by default where the CPU multiplies bf16 natively
    if mod.default_precisions(torch.device("cpu")) == "fp32,bf16":
        assert res["matd3_bf16_update_ms"] > 0 and res["peak_bf16_gflops"] > 0
    else:
        assert res["precisions"] == ["fp32"] and "matd3_bf16_update_ms" not in res
    assert res["narrow_kernel"] in ("bmm", "transposed")
    # the peak is the faster of the float32 routes measured, each one recorded
    routes = res["peak_gflops_by_route"]
    assert set(routes) == set(mod.peak_routes(torch.device("cpu"))) and "default" in routes
    assert res["peak_gflops"] == max(routes.values()) == routes[res["peak_route"]]


def test_buffer_throughput_runs(capsys: pytest.CaptureFixture) -> None:
    mod = _load("buffer_throughput")
    mod.main(["--json", "--capacity", "2000", "--batch", "64", "--steps", "2", "--repeats", "1",
              "--warmup", "1", "--chunk", "500", "--device", "cpu"])
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["prioritized"]["steps_per_s_median"] > 0 and res["uniform"]["steps_per_s_median"] > 0
    assert "tree_layouts" not in res


def test_buffer_throughput_times_tree_layouts(capsys: pytest.CaptureFixture) -> None:
    mod = _load("buffer_throughput")
    mod.main(["--capacity", "5000", "--batch", "32", "--steps", "2", "--repeats", "1",
              "--warmup", "1", "--chunk", "1000", "--device", "cpu",
              "--tree-layouts", "12:4,4:2", "--layout-rounds", "2"])
    out = capsys.readouterr().out
    assert "tree layout   12:4 (depths [12, 13])" in out and "(depths [4, 6, 8, 10, 12, 13])" in out
    with pytest.raises(SystemExit):
        mod.main(["--tree-layouts", "12-4"])
    assert "expected FIRST:STAGE pairs like 12:4, got '12-4'" in capsys.readouterr().err


def test_suite_table_fit_and_plots(tmp_path: Path) -> None:
    mod = _load("suite")
    assert mod.fit_power([1, 2, 4, 8], [3, 12, 48, 192]) == pytest.approx(2.0)
    results = {
        "machine": {"device": "cpu", "description": "test"},
        "env": {"flockrl/num_envs=1": 1e4, "flockrl/num_envs=4096": 1e7, "mpe2-simple_spread": 5e3},
        "update": {"shapes": {"n_agents": 5, "batch": 1024}, "matd3_update_ms": 20.0,
                   "maddpg_update_ms": 15.0, "matd3_update_gflops": 90.0, "maddpg_update_gflops": 99.0,
                   "matd3_peak_fraction": 0.55, "maddpg_peak_fraction": 0.6, "peak_gflops": 160.0,
                   "agilerl_matd3_learn_ms": 50.0, "speedup_vs_agilerl_with_sampling": 1.75},
        "buffer": {"batch": 1024, "capacity": 10**6, "prioritized": {"steps_per_s_median": 80.0},
                   "uniform": {"steps_per_s_median": 200.0}},
        "scaling": {"n_agents": [3, 5], "batch": [64, 128], "update_ms_vs_n": [1.0, 2.0],
                    "update_ms_vs_n_exponent": 1.36, "update_ms_vs_n_shared": [1.0, 1.5],
                    "update_ms_vs_n_shared_exponent": 0.8, "update_ms_vs_batch": [1.0, 2.0],
                    "update_ms_vs_batch_exponent": 1.0, "env_step_ms_vs_n": [1.0, 1.2],
                    "env_step_ms_vs_n_exponent": 0.36},
    }
    text = mod.table(results)
    assert "2,000x" in text and "2.50x" in text  # ratios to MPE and AgileRL
    assert "with PER sampling and priority updates / AgileRL speed-up | 1.75x" in text
    paths = mod.plots(results, tmp_path / "m")
    assert all(p.exists() and p.stat().st_size > 1000 for p in paths)


def test_checkpoint_curve_evaluates_every_saved_checkpoint(tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    import shutil

    from flockrl.train import resolve_config, train

    run = tmp_path / "run"
    cfg, env = resolve_config(None, {"episodes": 8, "num_envs": 4, "batch_size": 16, "buffer_size": 500,
                                     "learning_starts": 40, "train_every": 10, "progress": False,
                                     "tensorboard": False, "bias_every": 8, "bias_worlds": 2,
                                     "num_units": 16, "checkpoint_every": 4, "keep_checkpoints": True},
                              {"n_agents": 3, "n_obstacles": 2, "max_steps": 10})
    train(cfg, env, run)
    kept = sorted(p.name for p in (run / "checkpoints").glob("ep*.pt"))
    assert kept == ["ep0000004.pt", "ep0000008.pt"]
    (run / "snapshots").mkdir()  # a hand-made copy of latest.pt: the same 8 episodes as final.pt
    shutil.copy(run / "checkpoints" / "latest.pt", run / "snapshots" / "a.pt")
    mod = _load("checkpoint_curve")
    monkeypatch.setattr(sys, "argv", ["x", str(run), "--out", str(tmp_path / "out"), "--episodes", "4"])
    mod.main()
    rows = json.loads((tmp_path / "out" / "checkpoints.json").read_text())["runs"][str(run)]
    # the kept checkpoint at 4 episodes still holds its own weights after latest.pt moved on
    assert [r["episodes_trained"] for r in rows] == [4, 8]
    assert (tmp_path / "out" / "checkpoints.png").stat().st_size > 0

    # run again: unchanged checkpoints are not evaluated again, a changed one is
    evaluated = []
    real = mod.evaluate
    monkeypatch.setattr(mod, "evaluate", lambda run, **kw: evaluated.append(kw["checkpoint"].name)
                        or real(run, **kw))
    mod.main()
    assert evaluated == []
    assert json.loads((tmp_path / "out" / "checkpoints.json").read_text())["runs"][str(run)] == rows
    shutil.copy(run / "checkpoints" / "ep0000004.pt", run / "snapshots" / "a.pt")  # now 4 episodes
    mod.main()
    assert evaluated == ["a.pt"]
    again = json.loads((tmp_path / "out" / "checkpoints.json").read_text())["runs"][str(run)]
    assert [r["episodes_trained"] for r in again] == [4, 8]
    # final.pt is of the same episode as the last kept checkpoint: evaluated once, as that one
    assert again[1]["checkpoint"] == "ep0000008.pt"
    assert "final.pt" not in [p.name for p in mod.checkpoints(run)]

    # --also draws an earlier file's curves, and refuses one made on other episodes
    earlier = tmp_path / "earlier.json"
    earlier.write_text(json.dumps({"episodes": 4, "seed": 10_000, "runs": {"old/run-s0": again}}))
    monkeypatch.setattr(sys, "argv", ["x", str(run), "--out", str(tmp_path / "out"), "--episodes", "4",
                                      "--also", str(earlier)])
    mod.main()
    assert list(json.loads((tmp_path / "out" / "checkpoints.json").read_text())["runs"]) == [str(run)]
    earlier.write_text(json.dumps({"episodes": 5, "seed": 10_000, "runs": {}}))
    with pytest.raises(SystemExit, match="made with --episodes 5"):
        mod.main()

    # the figure's styles: a colour per config, a line style per seed inside it
    import yaml

    for name, over in (("s1", {"seed": 1}), ("lr", {"lr_actor": 1e-3})):
        cfg = yaml.safe_load((run / "config.yaml").read_text())
        cfg["train"].update(over)
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.yaml").write_text(yaml.safe_dump(cfg))
    styles = mod._styles([run, tmp_path / "s1", tmp_path / "lr"])
    assert styles[str(run)]["color"] == styles[str(tmp_path / "s1")]["color"] != styles[str(tmp_path / "lr")]["color"]
    assert styles[str(run)]["linestyle"] != styles[str(tmp_path / "s1")]["linestyle"]
    assert styles[str(run)]["marker"] != styles[str(tmp_path / "s1")]["marker"]


def test_ab_revisions_runs_both_sides(capsys: pytest.CaptureFixture) -> None:
    import subprocess

    root = BENCH.parent
    head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, check=False)
    if head.returncode:
        pytest.skip("not a git checkout")
    mod = _load("ab_revisions")
    med = mod.main(["HEAD", "--rounds", "1", "--script", "env_throughput.py", "--keys", "flockrl",
                    "--", "--num-envs", "1", "--steps", "2", "--repeats", "1", "--no-peers"])
    assert set(med) == {"ref", "new"}
    assert med["ref"]["flockrl/num_envs=1"] > 0 and med["new"]["flockrl/num_envs=1"] > 0
    assert "new/ref" in capsys.readouterr().out


def test_update_throughput_times_a_peer_in_turn_with_flockrl(monkeypatch: pytest.MonkeyPatch) -> None:
    """time_agilerl's protocol with a stand-in for AgileRL: every function is timed once per
    round, in turn, and the speed-up is the median of the rounds' ratios."""
    mod = _load("update_throughput")
    order: list[str] = []
    samples = mod.interleaved({"a": lambda: order.append("a"), "b": lambda: order.append("b")},
                              calls=2, repeats=3, warmup=1, device=mod.torch.device("cpu"))
    assert order == ["a", "a", "b", "b"] + ["a", "a", "b", "b"] * 3  # warm-up, then rounds in turn
    assert [len(v) for v in samples.values()] == [3, 3] and all(t > 0 for v in samples.values() for t in v)

    args = mod.parse_args(["--n-agents", "2", "--obs-dim", "4", "--batch", "16", "--units", "8",
                           "--calls", "2", "--repeats", "3", "--warmup", "1"])
    learner = mod.make_learner("matd3", 2, 4, 2, num_units=8)
    calls = []
    x, w = mod.torch.ones(4, 3), mod.torch.ones(3, 5)

    def fake_learn() -> None:  # one 4x3 @ 3x5 product per call: 120 FLOPs
        calls.append(1)
        mod.torch.mm(x, w)

    monkeypatch.setattr(mod, "agilerl_learn", lambda *a, **k: (fake_learn, None))
    cycles: list[int] = []
    res = mod.time_agilerl(args, mod.torch.device("cpu"), "matd3", {"fp32": learner},
                           {"fp32": lambda: cycles.append(1)})
    # warm-up + 3 rounds of 2 calls, then 2 calls counting its products
    assert len(calls) == 2 * (1 + 3) + 2 and res["note"] is None
    assert len(cycles) == 2 * (1 + 3)  # the sampling-included cycle is timed in the same rounds
    assert res["mflop"] == pytest.approx(120 / 1e6)
    assert res["speedup"]["fp32"] > 0 and res["ours_ms"]["fp32"] > 0 and res["ms"] > 0
    assert res["speedup_with_sampling"]["fp32"] > 0 and res["cycle_ms"]["fp32"] > 0
    monkeypatch.setattr(mod, "agilerl_learn", lambda *a, **k: (None, "agilerl not installed (agilerl)"))
    assert mod.time_agilerl(args, mod.torch.device("cpu"), "matd3", {"fp32": learner}) == {
        "ms": None, "note": "agilerl not installed (agilerl)", "speedup": {}, "ours_ms": {},
        "speedup_with_sampling": {}, "cycle_ms": {}}


def test_update_throughput_cycle_samples_updates_and_reprioritises() -> None:
    """The sampling-included cycle really samples from the buffer and writes priorities."""
    mod = _load("update_throughput")
    args = mod.parse_args(["--n-agents", "2", "--obs-dim", "4", "--batch", "16", "--units", "8",
                           "--buffer-fill", "1000"])
    buf = mod.make_buffer(args, mod.torch.device("cpu"))
    assert buf.size == 1000
    learner = mod.make_learner("matd3", 2, 4, 2, num_units=8)
    before = buf.tree.total().clone()
    mod.cycle_fn(learner, buf, args, mod.torch.device("cpu"))()
    assert learner.n_updates == 1 and not mod.torch.equal(buf.tree.total(), before)
    assert mod.make_buffer(mod.parse_args(["--no-buffer"]), mod.torch.device("cpu")) is None


def test_update_profile_times_every_stage() -> None:
    mod = _load("update_profile")
    res = mod.main(["--json", "--n-agents", "2", "--obs-dim", "4", "--batch", "16", "--units", "8",
                    "--calls", "4", "--warmup", "1", "--per", "--buffer-fill", "500", "--ops", "3"])
    ms = res["stages_ms"]
    # a float32 learner back-propagates by hand: autograd's actor loss never runs
    assert set(mod.STAGES) - {"actor_loss"} | {"sample", "update_priorities"} == set(ms)
    assert all(v > 0 for v in ms.values())
    assert ms["update"] >= ms["td_targets"] >= ms["target_actions"]  # nested stages count inside
    assert len(res["ops"]) == 3 and all(op["ms_per_update"] > 0 for op in res["ops"])
    # the timers are gone afterwards: the learner's methods are the class's again
    learner = mod.make_learner("matd3", 2, 4, 2, num_units=8)
    with mod.timed_methods(learner, {"update": "update"}, {}):
        assert "update" in vars(learner)
    assert "update" not in vars(learner)


@pytest.mark.parametrize("algo", ["matd3", "maddpg"])
@pytest.mark.parametrize("share", [False, True])
def test_flop_count_matches_the_products_the_update_runs(algo: str, share: bool,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """The analytic FLOP count behind the GFLOP/s and peak fractions equals the sum over the
    matrix products two real updates dispatch (backward included), recorded op by op.

    With the narrow layers' plain bmm kernels: the transposed ones (the default on AVX2 CPUs)
    turn the rank-1 input gradient of each 64 -> 1 layer into a broadcast multiply, which is
    not a dispatched product but is still counted (0.1% of the paper-sized update)."""
    monkeypatch.setenv("FLOCKRL_NARROW_MATMUL", "bmm")
    thr = _load("update_throughput")
    torch = thr.torch
    n, o, a, b = 3, 7, 2, 16
    learner = thr.make_learner(algo, n, o, a, torch.device("cpu"), num_units=8, share_params=share)
    batch = thr.synth_batch(n, b, o, a, torch.device("cpu"))
    learner.update(batch)  # MATD3's actor step comes on the 2nd call, inside the recording
    rec = thr.RecordMatmuls()
    with rec:
        learner.update(batch)
        learner.update(batch)
    executed = sum(count * thr.product_flop(name, *ops) for (name, *ops), count in rec.counts.items())
    assert executed > 0
    assert thr.learner_flops(learner, b) == pytest.approx(executed / 2, rel=1e-12)


def test_update_profile_matmul_floor(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FLOCKRL_NARROW_MATMUL", "bmm")  # every counted product dispatched
    mod = _load("update_profile")
    args = mod.parse_args(["--n-agents", "2", "--obs-dim", "4", "--batch", "16", "--units", "8",
                           "--warmup", "1"])
    floor = mod.matmul_floor(args, repeats=1, calls=2)
    assert floor["ms_per_update"] > 0 and floor["products"]
    assert floor["in_update_ms_per_update"] > 0
    assert floor["ms_per_update"] == pytest.approx(sum(r["ms_per_update"] for r in floor["products"]))
    assert floor["gflop_per_update"] == pytest.approx(
        _load("update_throughput").learner_flops(
            mod.learner_and_batch(args)[0], args.batch) / 1e9, rel=1e-9)


def test_record_matmuls_times_only_the_products() -> None:
    thr = _load("update_throughput")
    torch = thr.torch
    x = torch.ones(64, 64)
    with thr.RecordMatmuls() as rec:
        (x * 2).relu_().sum()
    assert rec.seconds == 0.0 and not rec.counts
    with thr.RecordMatmuls() as rec:
        torch.mm(x, x)
        torch.bmm(x[None], x[None])
    assert rec.seconds > 0.0 and sum(rec.counts.values()) == 2


def test_synthetic_batch_is_laid_out_like_a_replay_sample() -> None:
    """The update benchmarks feed the update what ReplayBuffer.sample gives it in training."""
    thr = _load("update_throughput")
    torch = thr.torch
    n, b, o, a = 3, 8, 5, 2
    s = thr.synth_batch(n, b, o, a, torch.device("cpu"))
    plain = thr.synth_batch(n, b, o, a, torch.device("cpu"), joint=False)
    assert s.obs.shape == (n, b, n, o) and s.actions.shape == (n, b, n, a)
    assert s.joint.shape == s.next_joint.shape == (n, b, n * (o + a))
    assert s.obs.data_ptr() == s.joint.data_ptr()  # a view, as in the buffer's sample
    assert torch.equal(s.joint, torch.cat([s.obs.reshape(n, b, -1), s.actions.reshape(n, b, -1)], -1))
    assert torch.equal(s.next_joint[..., : n * o], s.next_obs.reshape(n, b, -1))
    assert not s.next_joint[..., n * o:].any()
    for f in ("obs", "actions", "rewards", "next_obs", "terminated", "weights", "indices"):
        assert torch.equal(getattr(s, f), getattr(plain, f)), f
    assert not hasattr(plain, "joint")


def test_compile_critic_times_the_eager_critic_step(capsys: pytest.CaptureFixture) -> None:
    mod = _load("compile_critic")
    res = mod.main(["--modes", "eager", "--batch", "16", "--in-dim", "12", "--units", "8",
                    "--steps", "2", "--repeats", "1", "--warmup", "0", "--json"])
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == res
    assert res["eager"]["ms_median"] > 0 and res["shapes"]["batch"] == 16


def test_compile_critic_loss_is_the_twin_critics_weighted_error() -> None:
    """The benchmarked function against a per-agent, per-critic loop."""
    mod = _load("compile_critic")
    import torch

    g = torch.Generator().manual_seed(1)
    n, b, d, h = 3, 7, 5, 4
    x, y, w = torch.randn(n, b, d, generator=g), torch.randn(2, n, b, generator=g), torch.rand(n, b, generator=g)
    w1, b1 = torch.randn(n, d, 2 * h, generator=g), torch.randn(n, 1, 2 * h, generator=g)
    w2, b2 = torch.randn(2 * n, h, h, generator=g), torch.randn(2 * n, 1, h, generator=g)
    w3, b3 = torch.randn(2 * n, h, 1, generator=g), torch.randn(2 * n, 1, 1, generator=g)
    want = torch.zeros(())
    for i in range(n):
        for k in range(2):
            h1 = torch.relu(x[i] @ w1[i, :, k * h:(k + 1) * h] + b1[i, 0, k * h:(k + 1) * h])
            h2 = torch.relu(h1 @ w2[k * n + i] + b2[k * n + i, 0])
            q = (h2 @ w3[k * n + i] + b3[k * n + i, 0]).squeeze(-1)
            want = want + (w[i] * (q - y[k, i]) ** 2).mean()
    got = mod.critic_loss(x, y, w, w1, b1, w2, b2, w3, b3)
    assert torch.allclose(got, want, rtol=1e-5, atol=1e-5)


def test_narrow_kernels_runs_both_kernels() -> None:
    res = _load("narrow_kernels").main(["--json", "--calls", "1", "--repeats", "1",
                                        "--rows-scale", "0.01", "--update-rounds", "1",
                                        "--route-rounds", "1", "--update-calls", "2",
                                        "--update-batch", "16"])
    assert res["default_kernel"] in ("bmm", "transposed") and len(res["layers"]) == 4
    for layer in res["layers"]:
        assert all(layer[f"{k}_forward_backward_ms"] > 0 for k in ("bmm", "transposed"))
    switches = [(u["algo"], u["switch"]) for u in res["updates"]]
    want = [("matd3", "narrow"), ("maddpg", "narrow")]
    if res["onednn_switch_rounds"] is False:  # the route A/B only where oneDNN keeps float32
        want += [("matd3", "fp32-route"), ("maddpg", "fp32-route")]
    assert switches == want
    assert all(u["ratio"] > 0 and u["ratio_ci95"][0] <= u["ratio_ci95"][1] for u in res["updates"])


def test_the_device_check_rehearses_on_the_cpu(tmp_path: Path) -> None:
    """benchmarks/device_check.sh, the one call a GPU machine gets, run here at tiny sizes: every
    step succeeds and writes what it promises."""
    import os
    import subprocess

    env = {**os.environ, "FLOCKRL_CHECK_DEVICE": "cpu",
           "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    proc = subprocess.run(["bash", str(BENCH / "device_check.sh"), str(tmp_path)], env=env, check=False,
                          capture_output=True, text=True, timeout=280)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "device check: 0 step(s) failed" in proc.stdout
    assert json.loads((tmp_path / "system.json").read_text())["device"] == "cpu"
    assert " passed" in (tmp_path / "tests.txt").read_text()
    env_res = json.loads((tmp_path / "env.json").read_text().strip().splitlines()[-1])
    assert env_res["flockrl/num_envs=16"] > 0
    upd = json.loads((tmp_path / "update.json").read_text().strip().splitlines()[-1])
    assert upd["device"] == "cpu" and upd["matd3_update_ms"] > 0
    assert upd["projected_paper_run_min"]["matd3"] > 0


def test_interval_coverage_runs() -> None:
    res = _load("interval_coverage").main(["--seeds", "2", "--draws", "50", "--resamples", "20"])
    assert set(res) == {2} and set(res[2]) == {"bootstrap", "t"}
    assert 0.0 <= res[2]["bootstrap"] <= 1.0 and 0.0 <= res[2]["t"] <= 1.0


def test_peer_training_trains_validates_and_evaluates_the_peer(tmp_path: Path) -> None:
    """AgileRL's loop on simple_spread at a tiny budget; skipped without the [bench] peers."""
    pytest.importorskip("agilerl")
    pytest.importorskip("mpe2")
    peer_training = _load("peer_training")

    res = peer_training.main(["--episodes", "6", "--batch-size", "32", "--learning-starts", "0",
                              "--val-every", "3",
                              "--val-episodes", "2", "--eval-episodes", "3", "--out", str(tmp_path)])
    assert json.loads((tmp_path / "result.json").read_text()) == res
    assert res["env_steps"] == 6 * 25 and res["learn_calls"] == 1  # at step 100
    assert [v["episode"] for v in res["validation"]] == [3, 6]
    lo, hi = res["eval"]["return"]["ci95"]
    assert lo <= res["eval"]["return"]["mean"] <= hi and len(res["eval"]["return_per_agent"]) == 3


def test_twin_first_layer_ways_agree_and_time(capsys: pytest.CaptureFixture,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    mod = _load("twin_first_layer")
    torch = mod.torch
    fns = mod.first_layer_fns(3, 16, 11, 12)
    torch.testing.assert_close(fns["per_copy_forward"](), fns["fused_forward"]())
    torch.testing.assert_close(fns["per_copy_grad"](), fns["fused_grad"]())
    with monkeypatch.context() as m:  # the per-copy ways never fuse
        def fused(*args: object) -> None:
            raise AssertionError("fused")
        m.setattr(mod.nets, "fuse_copies", fused)
        m.setattr(mod.backprop, "fuse_copies", fused)
        fns["per_copy_forward"]()
        fns["per_copy_grad"]()
        with pytest.raises(AssertionError, match="fused"):
            fns["fused_forward"]()
    res = mod.main(["--agents", "2", "--obs-dim", "4", "--batch", "16", "--units", "12",
                    "--calls", "2", "--repeats", "1", "--update-rounds", "2",
                    "--update-calls", "1"])
    assert res["fused_forward_ms"] > 0 and res["per_copy_grad_ms"] > 0
    assert res["paired_ratio"] > 0 and len(res["paired_ratio_central80"]) == 2
    assert "whole MATD3 updates" in capsys.readouterr().out
    # the switch is restored: the learner's float32 passes take the per-copy path again
    assert mod.nets.per_copy_products is mod.backprop.per_copy_products
    with torch.no_grad():
        assert mod.nets.per_copy_products(torch.ones(2, 3, 4), torch.ones(4, 4, 12))
