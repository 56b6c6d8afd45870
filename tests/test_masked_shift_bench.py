"""bench/masked_shift.py: how far masking a UAV's action moves a checkpoint's critic, and the advantage spread."""
from __future__ import annotations

import math

import pytest
from hydra import compose, initialize_config_module

from _bench import load_bench
from _checkpoints import write_untrained_checkpoint
from code_torchrl.config import register_configs
from code_torchrl.train import Trainer

bench = load_bench("masked_shift")

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def finite_rows(report, n):
    rows = [report.shift, report.shift_mean, *report.advantage_std.values(), *report.advantage_mean.values()]
    return all(len(row) == n and all(math.isfinite(x) for x in row) for row in rows)


def test_an_untrained_checkpoint_is_measured_on_a_rollout(tmp_path, capsys):
    ckpt = write_untrained_checkpoint(tmp_path / "checkpoint.pt", env="2u1o")
    report, source = bench.measure(str(ckpt), steps=64, seed=0)
    assert source.startswith("rollout of the exploring policy") and report.steps == 64
    assert report.num_samples == 10 and finite_rows(report, 2)
    assert all(x > 0 for x in report.shift) and set(report.advantage_std) == {"counterfactual", "default_action"}
    again, _ = bench.measure(str(ckpt), steps=64, seed=0)
    assert again == report  # the same seed, the same transitions and draws
    bench.main([str(ckpt), "--steps", "32", "--samples", "2"])
    out = capsys.readouterr().out.splitlines()
    assert "32 transitions from the rollout" in out[0] and "K = 2" in out[0]
    assert out[1].startswith("| UAV |") and len(out) == 3 + 2  # a row per UAV


def test_a_run_folder_is_measured_on_its_replay_buffer(tmp_path):
    """A short run with both new options, then the bench on the buffer saved with its checkpoint."""
    register_configs()
    overrides = ["env=2u1o", "train.episodes=8", "train.num_envs=8", "train.warmup_episodes=8", "train.eval_every=8",
                 "train.eval_episodes=2", "train.checkpoint_every=8", "train.progress=false", "env.max_steps=20",
                 "algo.batch_episodes=4", "algo.num_samples=2", "algo.mask_dropout=0.5", "algo.actor_update=on_policy",
                 f"run_dir={tmp_path}"]
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        trainer = Trainer(compose("config", overrides=overrides))
    summary = trainer.run()  # both options through the application
    assert summary["updates"] > 0 and trainer.learner.loss.mask_dropout == 0.5
    assert trainer.learner.loss.actor_update == "on_policy" and math.isfinite(summary["train_last100_reward_mean"])
    report, source = bench.measure(str(tmp_path / "checkpoint.pt"), steps=50, seed=1)
    assert source == "replay buffer buffer-000000008.pt" and report.steps == 50 and report.num_samples == 2
    assert finite_rows(report, 2)
    flown, source = bench.measure(str(tmp_path / "checkpoint.pt"), steps=50, seed=1, rollout=True)
    assert source.startswith("rollout of the exploring policy") and finite_rows(flown, 2)


def test_bad_arguments_and_critics_without_mask_bits_are_one_line_errors(tmp_path):
    with pytest.raises(SystemExit, match="--steps=0 and --samples=None must be >= 1"):
        bench.main([str(tmp_path / "x.pt"), "--steps", "0"])
    with pytest.raises(SystemExit, match="masked_shift: "):
        bench.main([str(tmp_path / "missing.pt")])
    ckpt = write_untrained_checkpoint(tmp_path / "vdn" / "checkpoint.pt", env="2u1o", overrides=["algo=vdn"])
    with pytest.raises(SystemExit, match="algo 'vdn' has no mask-aware central critic"):
        bench.main([str(ckpt)])
