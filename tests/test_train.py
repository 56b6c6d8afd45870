"""The training application: smoke run, TensorBoard events, checkpoints, resume, errors."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module

from code_torchrl.checkpoint import load_checkpoint, save_checkpoint
from code_torchrl.train import Trainer, train
from code_torchrl.trained_actor import load_actor

SMALL = [
    "train.episodes=48", "train.num_envs=8", "train.warmup_episodes=8", "train.eval_every=48",
    "train.eval_episodes=8", "train.checkpoint_every=24", "train.progress=false", "algo.batch_episodes=4",
    "algo.num_samples=2", "env.max_steps=30",
]


def make_cfg(run_dir: Path, *overrides: str):
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        return compose("config", overrides=[*SMALL, f"run_dir={run_dir}", *overrides])


def tb_scalars(run_dir: Path, tag: str) -> list[tuple[int, float]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = []
    for path in sorted((run_dir / "tensorboard").rglob("events.out.tfevents.*")):
        acc = EventAccumulator(str(path), size_guidance={"scalars": 0})
        acc.Reload()
        if tag in acc.Tags()["scalars"]:
            events += [(e.step, e.value) for e in acc.Scalars(tag)]
    return sorted(events)


def test_smoke_training_writes_events_checkpoint_and_summary(tmp_path):
    summary = train(make_cfg(tmp_path))
    assert summary["episodes"] >= 48 and summary["updates"] > 0
    assert (tmp_path / "checkpoint.pt").is_file() and (tmp_path / "summary.json").is_file()
    assert json.loads((tmp_path / "summary.json").read_text())["episodes"] == summary["episodes"]
    rewards = tb_scalars(tmp_path, "train/episode_reward")
    assert len(rewards) == summary["episodes"]
    assert tb_scalars(tmp_path, "loss/loss_value") and tb_scalars(tmp_path, "eval/success_rate")
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert state["counters"]["episodes"] == summary["episodes"]


def test_resume_continues_counters_and_optimiser(tmp_path):
    first = train(make_cfg(tmp_path, "train.episodes=24"))
    before = load_checkpoint(tmp_path / "checkpoint.pt")
    second = train(make_cfg(tmp_path, "train.episodes=48", "train.resume=true"))
    after = load_checkpoint(tmp_path / "checkpoint.pt")
    assert second["episodes"] > first["episodes"] and second["updates"] > first["updates"]
    steps_before = before["learner"]["optimizers"]["critic"]["state"][0]["step"]
    steps_after = after["learner"]["optimizers"]["critic"]["state"][0]["step"]
    assert float(steps_after) == float(steps_before) + (second["updates"] - first["updates"])
    episodes = [step for step, _ in tb_scalars(tmp_path, "train/episode_reward")]
    assert episodes == sorted(set(episodes)) and episodes[-1] == second["episodes"] - 1
    # CPU time and peak memory are counted over both processes' work (here one process trained twice)
    assert 0 < first["cpu_time_s"] < after["counters"]["cpu"] <= second["cpu_time_s"]
    assert second["peak_memory_mb"] >= first["peak_memory_mb"] > 50


def test_a_run_resumed_from_a_checkpoint_without_a_cpu_count_reports_none(tmp_path):
    train(make_cfg(tmp_path, "train.episodes=24"))
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    del state["counters"]["cpu"], state["counters"]["peak_memory_mb"]  # as written before they were counted
    save_checkpoint(tmp_path / "checkpoint.pt", state)
    second = train(make_cfg(tmp_path, "train.episodes=48", "train.resume=true"))
    assert second["cpu_time_s"] is None and second["peak_memory_mb"] > 50


def test_finished_run_drops_its_buffer_only_when_asked(tmp_path, caplog):
    kept, dropped = tmp_path / "kept", tmp_path / "dropped"
    train(make_cfg(kept, "train.episodes=24"))
    train(make_cfg(dropped, "train.episodes=24", "train.keep_buffer=false"))
    assert [p.name for p in kept.glob("buffer*.pt")] == ["buffer-000000024.pt"]
    assert not list(dropped.glob("buffer*.pt")) and (dropped / "checkpoint.pt").is_file()
    with caplog.at_level("WARNING"):
        extended = train(make_cfg(dropped, "train.episodes=48", "train.resume=true"))
    assert extended["episodes"] >= 48 and "empty replay buffer" in caplog.text


def test_existing_run_folder_is_not_overwritten_silently(tmp_path):
    train(make_cfg(tmp_path, "train.episodes=8", "train.warmup_episodes=100"))
    with pytest.raises(ValueError, match="train.resume=true"):
        Trainer(make_cfg(tmp_path, "train.warmup_episodes=100"))
    with pytest.raises(ValueError, match=r"another config \(train.warmup_episodes: 100 -> 8\)"):
        Trainer(make_cfg(tmp_path))


def test_run_is_exactly_the_episodes_asked_for(tmp_path):
    summary = train(make_cfg(tmp_path, "train.episodes=12", "train.eval_every=12", "train.checkpoint_every=12"))
    assert summary["episodes"] == 12  # num_envs is 8: the second batch gives only 4 of its episodes
    assert [step for step, _ in tb_scalars(tmp_path, "train/episode_reward")] == list(range(12))
    assert load_checkpoint(tmp_path / "buffer-000000012.pt")["buffer"]["filled"] == 12


def test_frames_timers_and_final_test_metrics_in_the_hparams(tmp_path):
    summary = train(make_cfg(tmp_path, "train.episodes=16", "train.eval_every=16"))
    steps = [value for _, value in tb_scalars(tmp_path, "train/steps")]
    frames = tb_scalars(tmp_path, "counters/total_frames")
    assert [step for step, _ in frames] == [8, 16] and frames[-1][1] == sum(steps) == summary["total_frames"]
    for timer in ("collection_s", "update_s", "evaluation_s"):
        values = [value for _, value in tb_scalars(tmp_path, f"time/{timer}")]
        assert (values == sorted(values) and summary["time_s"][timer] >= values[-1] - 1e-4  # float32 events
                and values[0] >= 0)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    session = EventAccumulator(str(tmp_path / "tensorboard" / "hparams-16"))
    session.Reload()
    assert session.Scalars("hparams/test_success_rate")[0].value == pytest.approx(summary["eval"]["success_rate"])
    assert "_hparams_/session_start_info" in session.PluginTagToContent("hparams")  # the HParams view's session


def test_stop_at_success_ends_the_run_at_the_first_validation_that_reaches_it(tmp_path, monkeypatch):
    import code_torchrl.train as train_module

    real = train_module.summarise
    validations = []

    def rising(metrics):  # the first two validations succeed at 0.5, then 0.75; everything after as it is
        result = real(metrics)
        if len(validations) < 2:
            validations.append(result)
            result = {**result, "success_rate": 0.25 * (len(validations) + 1)}
        return result

    monkeypatch.setattr(train_module, "summarise", rising)
    args = ("train.eval_every=8", "train.checkpoint_every=8", "train.stop_at_success=0.75")
    summary = train(make_cfg(tmp_path, *args))
    assert summary["episodes"] == 16 and summary["stopped_at_success"] == 0.75  # not the 48 asked for
    assert set(summary["time_to_success_s"]) == {"0.75"}
    assert load_checkpoint(tmp_path / "checkpoint.pt")["counters"]["episodes"] == 16
    assert [step for step, _ in tb_scalars(tmp_path, "eval/success_rate")] == [8, 16]
    assert train(make_cfg(tmp_path, *args)) == summary  # a rerun finds it finished (also at a lower level)
    assert train(make_cfg(tmp_path, "train.eval_every=8", "train.checkpoint_every=8",
                          "train.stop_at_success=0.5")) == summary
    longer = train(make_cfg(tmp_path, "train.eval_every=8", "train.checkpoint_every=8", "train.resume=true"))
    assert longer["episodes"] == 48 and "stopped_at_success" not in longer  # without the stop it goes on


def test_csv_logger_writes_the_same_scalars(tmp_path):
    summary = train(make_cfg(tmp_path, "logger=csv", "train.episodes=16", "train.eval_every=16"))
    scalars = tmp_path / "csv" / "scalars"
    rows = (scalars / "train" / "episode_reward.csv").read_text().splitlines()
    assert [int(row.split(",")[0]) for row in rows] == list(range(16))
    assert ((scalars / "counters" / "total_frames.csv").read_text().splitlines()[-1]
            == f"16,{float(summary['total_frames'])}")
    assert (scalars / "eval" / "success_rate.csv").is_file() and not (tmp_path / "tensorboard").exists()


def all_scalars(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """Every TensorBoard scalar of a run but the clocks (``time/*``, ``*wall_time*``)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir / "tensorboard"), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]
            if not tag.startswith("time/") and "wall_time" not in tag}


def test_same_seed_same_learning_curve(tmp_path):
    """The project is deterministic: the same seed gives the same scalars, bit for bit."""
    a = train(make_cfg(tmp_path / "a", "train.episodes=24"))
    b = train(make_cfg(tmp_path / "b", "train.episodes=24"))
    scalars = all_scalars(tmp_path / "a")
    assert {"train/episode_reward", "loss/loss_value", "loss/q_tot", "eval/success_rate"} <= set(scalars)
    assert scalars == all_scalars(tmp_path / "b")
    assert a["eval"] == b["eval"]
    c = train(make_cfg(tmp_path / "c", "train.episodes=24", "seed=1"))
    assert all_scalars(tmp_path / "c")["train/episode_reward"] != scalars["train/episode_reward"]
    assert c["episodes"] == a["episodes"]


@pytest.mark.parametrize(
    "override, message",
    [
        ("reward=mean", "reward='mean' is invalid; allowed: ave | min"),
        ("algo.actor_update=sgd", "algo.actor_update='sgd' is invalid"),
        ("env.d_obs=-1", "d_obs=-1.0 is invalid"),
        ("algo.gamma=1.5", "algo.gamma=1.5 is invalid"),
        ("algo=vdn algo.n_bins=5",
         "algo.n_bins is not an option of algo=vdn; its options: action_penalty, actor_features"),
        ("train.foo=1", "Could not override 'train.foo'. Key 'foo' not in 'TrainConfig'"),
        ("logger=wandb", "logger='wandb' is invalid; allowed: tensorboard | csv"),
        ("train.stop_at_success=1.5", "train.stop_at_success=1.5 is invalid; allowed: a success rate in [0, 1]"),
        pytest.param("device=cuda", "device='cuda' is invalid; allowed: cpu (torch.cuda.is_available() is False",
                     marks=pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is there")),
    ],
)
def test_bad_values_fail_in_one_line_before_work(tmp_path, override, message):
    proc = subprocess.run(
        [sys.executable, "-m", "code_torchrl.train", *override.split(), f"hydra.run.dir={tmp_path}",
         "train.progress=false"],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and message in lines[0], proc.stderr
    assert list(tmp_path.iterdir()) == []  # no config.yaml, train.log or .hydra/ either


def test_interrupted_checkpoint_write_keeps_previous_file(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, {"value": torch.tensor(1)})

    def crash(*args, **kwargs):
        raise KeyboardInterrupt  # a kill in the middle of writing

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, {"value": torch.tensor(2)})
    monkeypatch.undo()
    assert int(load_checkpoint(path)["value"]) == 1
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]


def test_foreign_checkpoint_gives_one_line_error(tmp_path):
    path = tmp_path / "checkpoint.pt"
    path.write_bytes(os.urandom(64))
    with pytest.raises(ValueError, match="cannot be read as a code-torchrl checkpoint"):
        load_checkpoint(path)


def test_best_actor_is_chosen_on_validation_seeds_and_tested_on_held_back_ones(tmp_path):
    summary = train(make_cfg(tmp_path, "train.eval_every=16"))
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    assert state["best"]["episode"] == summary["eval_best_episode"] > 0
    assert set(summary["eval"]) == set(summary["eval_last"]) >= {"success_rate", "collision_rate"}
    best, _ = load_actor(str(tmp_path / "checkpoint.pt"))
    last, _ = load_actor(str(tmp_path / "checkpoint.pt"), which="last")
    same = all(torch.equal(a, b) for a, b in zip(best.state_dict().values(), last.state_dict().values()))
    assert same == (summary["eval_best_episode"] == summary["episodes"])
    with pytest.raises(ValueError, match="which='first' is invalid"):
        load_actor(str(tmp_path / "checkpoint.pt"), which="first")


@pytest.mark.parametrize("preset", ["5u3o", "8u4o", "16u8o"])
def test_larger_swarm_presets_train(tmp_path, preset):
    summary = train(make_cfg(tmp_path, f"env={preset}", "train.episodes=8", "train.warmup_episodes=4",
                             "train.eval_every=8", "train.num_envs=4", "train.eval_episodes=4"))
    assert summary["env"] == preset and summary["updates"] > 0
    assert all(torch.isfinite(torch.tensor(v)) for v in summary["eval"].values())


def test_multi_process_collection_trains(tmp_path):
    summary = train(make_cfg(tmp_path, "train.collector_workers=2", "train.episodes=16", "train.eval_every=16"))
    assert summary["episodes"] >= 16 and summary["updates"] > 0


def test_collector_workers_must_divide_num_envs(tmp_path):
    with pytest.raises(ValueError, match="train.collector_workers=3 is invalid"):
        train(make_cfg(tmp_path, "train.collector_workers=3"))
