"""code-eval: Table 2 metrics, JSON + markdown output, clear errors; the trajectory figure."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_module

from code_torchrl.evaluate import EvalError, build_policy, run_evaluation

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _checkpoints import write_untrained_checkpoint  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TABLE_KEYS = ("reaction_ms_mean", "reaction_ms_std", "energy_episode_mean", "energy_uav_mean", "d_u2o_mean",
              "d_u2u_mean", "collision_rate", "success_rate", "episode_reward_mean")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def eval_cfg(out_dir: Path, *overrides: str, config: str = "eval"):
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        return compose(config, overrides=[f"out_dir={out_dir}", "progress=false", *overrides] if config == "eval"
                       else [f"out_dir={out_dir}", *overrides])


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("ckpt")
    return {env: write_untrained_checkpoint(root / env / "checkpoint.pt", env) for env in ("2u1o", "3u2o")}


def test_two_policies_write_json_and_markdown(tmp_path):
    cfg = eval_cfg(tmp_path, "policies=[straight,e2coop]", "episodes=3", "planners.e2coop.particles=20",
                   "planners.e2coop.iterations=10")
    payload = run_evaluation(cfg)
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["scenario"] == "3U2O" and data["episodes"] == 3
    assert set(data["results"]) == {"straight", "e2coop"}
    for label, row in data["results"].items():
        for key in TABLE_KEYS:
            assert isinstance(row[key], float), (label, key)
        assert row["reaction_ms_mean"] > 0
    assert data["results"]["straight"]["collision_rate"] == 1.0
    for row in data["results"].values():  # every episode ends in exactly one of the four ways
        outcomes = row["success_rate"] + row["collision_rate"] + row["exit_rate"] + row["timeout_rate"]
        assert abs(outcomes - 1.0) < 1e-9
        assert row["success_rate"] <= row["arrival_rate"] <= 1.0  # a success brings every UAV home
        # every collision is with an obstacle, another UAV or both
        assert max(row["collision_u2o_rate"], row["collision_u2u_rate"]) <= row["collision_rate"]
        assert row["collision_u2o_rate"] + row["collision_u2u_rate"] >= row["collision_rate"] - 1e-9
    table = (tmp_path / "table.md").read_text().strip().splitlines()
    assert len(table) == 2 + 2 and "reaction time" in table[0] and table[2].startswith("| straight |")
    assert payload["results"].keys() == data["results"].keys()


def test_episodes_cut_by_the_horizon_count_as_timed_out(tmp_path):
    row = run_evaluation(eval_cfg(tmp_path, "env=2u1o", "env.max_steps=3", "policies=[straight]",
                                  "episodes=4"))["results"]["straight"]
    assert row["timeout_rate"] == 1.0 and row["exit_rate"] == 0.0 and row["collision_rate"] == 0.0
    assert row["arrival_rate"] == 0.0  # nobody reaches a target in 3 steps


def test_arrival_rate_counts_the_uavs_home_at_the_end(tmp_path):
    # no obstacles, path following: every UAV arrives in every episode
    row = run_evaluation(eval_cfg(tmp_path, "env=2u1o", "env.n_obstacles=0", "policies=[straight]",
                                  "episodes=4"))["results"]["straight"]
    assert row["success_rate"] == 1.0 and row["arrival_rate"] == 1.0


def test_checkpoint_policy_and_batched_episodes_match(tmp_path, checkpoints):
    ckpt = checkpoints["3u2o"]
    one = run_evaluation(eval_cfg(tmp_path / "a", f"policies=[{ckpt},apf]", "episodes=4", "batch_envs=2"))
    two = run_evaluation(eval_cfg(tmp_path / "b", f"policies=[{ckpt},apf]", "episodes=4", "batch_envs=2"))
    assert len(one["results"]) == 2
    for label in one["results"]:
        for key in ("energy_episode_mean", "d_u2o_mean", "collision_rate", "episode_reward_mean"):
            assert one["results"][label][key] == two["results"][label][key], (label, key)


def test_mismatched_checkpoint_names_both_shapes(tmp_path, checkpoints):
    with pytest.raises(EvalError) as err:
        run_evaluation(eval_cfg(tmp_path, f"policies=[straight,{checkpoints['2u1o']}]", "episodes=2"))
    msg = str(err.value)
    assert "2U1O" in msg and "n_uavs=2, n_obstacles=1" in msg and "3U2O" in msg and "n_uavs=3, n_obstacles=2" in msg
    assert "\n" not in msg
    assert not (tmp_path / "results.json").exists()  # checked before any episode runs


def test_missing_checkpoint_is_one_line(tmp_path):
    with pytest.raises(EvalError, match="neither a planner .* nor an existing checkpoint file"):
        run_evaluation(eval_cfg(tmp_path, f"policies=[{tmp_path / 'nope.pt'}]", "episodes=2"))


def test_cli_runs_and_reports_errors(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    ok = subprocess.run(
        [sys.executable, "-m", "code_torchrl.evaluate", "policies=[straight,random]", "episodes=2", "env=2u1o",
         f"out_dir={tmp_path}", "progress=false"], capture_output=True, text=True, cwd=tmp_path, env=env)
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert "| straight |" in ok.stdout and (tmp_path / "results.json").is_file() and (tmp_path / "table.md").is_file()
    bad = subprocess.run(
        [sys.executable, "-m", "code_torchrl.evaluate", f"policies=[{tmp_path / 'missing.pt'}]", f"out_dir={tmp_path}"],
        capture_output=True, text=True, cwd=tmp_path, env=env)
    assert bad.returncode == 2
    assert bad.stderr.strip().count("\n") == 0 and bad.stderr.startswith("code-eval: error: policy ")


def test_trajectory_figure_png_and_gif(tmp_path):
    from code_torchrl.figures import make_figures

    cfg = eval_cfg(tmp_path, "policies=[apf,straight]", "env=2u1o", "times=[2,6]", "env.max_steps=12", config="figure")
    written = make_figures(cfg)
    png, gif = Path(written["png"]), Path(written["gif"])
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    assert gif.read_bytes()[:3] == b"GIF"


def test_out_dir_below_a_file_is_one_line_and_writes_nothing(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    (tmp_path / "file").write_text("x")
    bad = subprocess.run(
        [sys.executable, "-m", "code_torchrl.evaluate", "env=2u1o", "policies=[straight]", "episodes=2",
         "progress=false", f"out_dir={tmp_path / 'file' / 'sub'}"],
        capture_output=True, text=True, cwd=tmp_path, env=env)
    assert bad.returncode == 2
    lines = bad.stderr.strip().splitlines()
    assert len(lines) == 1 and "out_dir=" in lines[0] and "is a file, not a folder" in lines[0], bad.stderr
    assert [p.name for p in tmp_path.iterdir()] == ["file"]  # not even Hydra's runs/eval/... folder


def test_help_lists_only_the_groups_code_eval_uses(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run([sys.executable, "-m", "code_torchrl.evaluate", "--help"], capture_output=True, text=True,
                          cwd=tmp_path, env=env)
    assert proc.returncode == 0 and "env: 2u1o, 3u2o, 5u3o, 8u4o, 16u8o" in proc.stdout
    assert "algo:" not in proc.stdout and "experiment:" not in proc.stdout


def test_trajectory_figure_has_units_a_legend_and_its_own_command_name(tmp_path):
    import tomllib

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from code_torchrl.figures import draw_scene, legend_handles, record_episode
    from code_torchrl.planners import make_planner

    cfg = eval_cfg(tmp_path, "policies=[straight]", "env=3u2o", "env.max_steps=4", config="figure")
    episode = record_episode(cfg, make_planner("straight"), 0, label="straight")
    fig, ax = plt.subplots()
    draw_scene(ax, episode, 2)
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x (m)", "y (m)")
    plt.close(fig)
    labels = [h.get_label() for h in legend_handles(3)]
    assert labels[:3] == ["UAV 1 (flown)", "UAV 2 (flown)", "UAV 3 (flown)"]
    assert {"obstacle (moved)", "target", "planned path"} <= set(labels)
    scripts = tomllib.loads(
        Path(__file__).resolve().parents[1].joinpath("pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["code-figure"] == "code_torchrl.figures:main"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    bad = subprocess.run([sys.executable, "-m", "code_torchrl.figures", "policies=[nope]", f"out_dir={tmp_path}"],
                         capture_output=True, text=True, cwd=tmp_path, env=env)
    assert bad.returncode == 2 and bad.stderr.startswith("code-figure: error: ") and bad.stderr.count("\n") == 1


def test_a_shielded_checkpoint_is_its_own_row(tmp_path, checkpoints):
    ckpt = checkpoints["3u2o"]
    cfg = eval_cfg(tmp_path, f"policies=[{ckpt},shield:{ckpt}]", "episodes=4", "batch_envs=4", "shield_buffer=3")
    policy = build_policy(f"shield:{ckpt}", cfg)
    assert policy.shield_buffer == 3.0 and build_policy(str(ckpt), cfg).shield_buffer is None
    out = run_evaluation(cfg)
    assert set(out["results"]) == {f"code:{ckpt}", f"code+shield:{ckpt}"}
    with pytest.raises(EvalError, match="shield_buffer=-1.0 is invalid"):
        run_evaluation(eval_cfg(tmp_path / "x", f"policies=[shield:{ckpt}]", "shield_buffer=-1", "episodes=2"))
    with pytest.raises(EvalError, match="shield_other_turns=0 is invalid"):
        run_evaluation(eval_cfg(tmp_path / "z", f"policies=[shield:{ckpt}]", "shield_other_turns=0", "episodes=2"))
    assert build_policy(f"shield:{ckpt}", eval_cfg(tmp_path / "w", "shield_other_turns=5")).shield_other_turns == 5
    with pytest.raises(EvalError, match="neither a planner"):
        run_evaluation(eval_cfg(tmp_path / "y", f"policies=[shield:{tmp_path / 'nope.pt'}]", "episodes=2"))


def test_last_flies_the_runs_final_actor_not_the_chosen_one(tmp_path, checkpoints):
    import torch

    from code_torchrl.checkpoint import load_checkpoint, save_checkpoint
    from code_torchrl.evaluate import checkpoint_of
    from code_torchrl.trained_actor import actor_weights

    state = load_checkpoint(checkpoints["3u2o"])
    final = actor_weights(state, "last")
    state["best"] = {"actor": {key: value + 0.5 for key, value in final.items()}, "episode": 1, "score": 0.0}
    ckpt = tmp_path / "chosen" / "checkpoint.pt"
    ckpt.parent.mkdir()
    save_checkpoint(ckpt, state)
    assert checkpoint_of(f"shield:last:{ckpt}") == checkpoint_of(f"last:shield:{ckpt}") == (str(ckpt), True, "last")
    assert checkpoint_of(str(ckpt)) == (str(ckpt), False, "best")
    cfg = eval_cfg(tmp_path, f"policies=[{ckpt},last:{ckpt}]", "episodes=2", "batch_envs=2")
    chosen, last = build_policy(str(ckpt), cfg), build_policy(f"last:{ckpt}", cfg)
    assert last.name == f"code@last:{ckpt}" and chosen.name == f"code:{ckpt}"
    for key, value in last.actor.state_dict().items():
        assert torch.equal(value, final[key]) and torch.equal(chosen.actor.state_dict()[key], final[key] + 0.5)
    assert set(run_evaluation(cfg)["results"]) == {f"code:{ckpt}", f"code@last:{ckpt}"}
