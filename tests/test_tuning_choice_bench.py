"""bench/tuning_choice.py: the tuning search's rule (the shared point unless another beats it by the margin)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import yaml
from hydra import compose, initialize_config_dir

import code_torchrl.conf as shipped
from _bench import load_bench
from code_torchrl.config import register_configs

bench = load_bench("tuning_choice")


def fake_run(root, algo, actor_lr, critic_lr, rates, seed=0):
    """A finished run logged with logger=csv: its validations' success rates."""
    run = root / algo / f"lr{actor_lr}-{critic_lr}" / f"seed{seed}"
    (run / "csv" / "scalars" / "eval").mkdir(parents=True)
    cfg = {"env": {"name": "2u1o"}, "reward": "ave", "seed": seed,
           "algo": {"name": algo, "actor_update": "dpg", "actor_lr": actor_lr, "critic_lr": critic_lr}}
    (run / "config.yaml").write_text(yaml.safe_dump(cfg))
    (run / "summary.json").write_text(json.dumps({"episodes": 1500}))
    lines = [f"{250 * (i + 1)},{rate}" for i, rate in enumerate(rates)]
    (run / "csv" / "scalars" / "eval" / "success_rate.csv").write_text("\n".join(lines) + "\n")


def test_the_rule_keeps_the_shared_point_within_the_margin():
    shared = bench.SHARED
    assert bench.choose({shared: 0.90, (1e-3, 2e-3): 0.94}, 0.05) == shared
    assert bench.choose({shared: 0.90, (1e-3, 2e-3): 0.96, (2.5e-4, 5e-4): 0.99}, 0.05) == (2.5e-4, 5e-4)
    with pytest.raises(ValueError, match="shared learning rates"):
        bench.choose({(1e-3, 2e-3): 0.5}, 0.05)


def test_the_table_scores_the_last_validations(tmp_path, capsys):
    fake_run(tmp_path, "vdn", 5e-4, 1e-3, [0.0, 0.2, 0.5, 0.5, 0.5, 0.5])
    fake_run(tmp_path, "vdn", 1e-3, 2e-3, [0.0, 0.5, 0.9, 0.8, 0.7, 0.9])  # last three: 0.80
    fake_run(tmp_path, "coma", 5e-4, 1e-3, [0.0, 0.0, 0.0, 0.02, 0.0, 0.01])
    fake_run(tmp_path, "coma", 5e-4, 1e-3, [0.0, 0.0, 0.0, 0.0, 0.0, 0.03], seed=1)  # the two seeds average: 0.01
    bench.main([str(tmp_path), "--json", str(tmp_path / "out.json")])
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "| algorithm | 0.0005 / 0.001 | 0.001 / 0.002 | chosen (actor / critic lr) |"
    assert lines[2] == "| coma | 0.01 | — | 0.0005 / 0.001 (shared) |"
    assert json.loads((tmp_path / "out.json").read_text())["scores"]["coma"]["0.0005/0.001"] == pytest.approx(0.01)
    assert lines[3] == "| vdn | 0.50 | 0.80 | 0.001 / 0.002 |"
    saved = json.loads((tmp_path / "out.json").read_text())
    assert saved["chosen"]["vdn"] == {"actor_lr": 1e-3, "critic_lr": 2e-3}


def test_the_choice_is_written_as_a_tuning_hydra_composes(tmp_path, capsys):
    fake_run(tmp_path, "vdn", 5e-4, 1e-3, [0.5, 0.5, 0.5])
    fake_run(tmp_path, "vdn", 1e-3, 2e-3, [0.9, 0.9, 0.9])
    fake_run(tmp_path, "code", 5e-4, 1e-3, [1.0, 1.0, 1.0])
    conf = tmp_path / "conf"
    bench.main([str(tmp_path), "--write-tuning", str(conf)])
    assert sorted(p.name for p in conf.rglob("*.yaml")) == ["searched.yaml", "searched_vdn.yaml"]  # code stays shared
    assert (yaml.safe_load((conf / "tuning_keys" / "searched_vdn.yaml").read_text())
            == {"actor_lr": 1e-3, "critic_lr": 2e-3})
    # written into a copy of the shipped configs, the choice replaces the shipped one whole
    tree = tmp_path / "tree"
    shutil.copytree(Path(shipped.__file__).parent, tree)
    (tree / "tuning_keys" / "searched_code.yaml").write_text("actor_lr: 0.123\ncritic_lr: 0.456\n")  # an earlier choice
    bench.main([str(tmp_path), "--write-tuning", str(tree)])
    assert not (tree / "tuning_keys" / "searched_code.yaml").exists()
    register_configs()
    with initialize_config_dir(config_dir=str(tree), version_base="1.3"):
        vdn = compose("config", overrides=["algo=vdn", "tuning=searched"])
        code = compose("config", overrides=["algo=code", "tuning=searched"])
    assert ((vdn.algo.actor_lr, vdn.algo.critic_lr) == (1e-3, 2e-3)
            and (code.algo.actor_lr, code.algo.critic_lr) == (5e-4, 1e-3))


def test_an_empty_folder_is_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit):
        bench.main([str(tmp_path)])
    assert "holds no finished run" in capsys.readouterr().err.splitlines()[-1]


def test_per_seed_scores_are_listed_in_seed_order(tmp_path, capsys):
    fake_run(tmp_path, "vdn", 5e-4, 1e-3, [0.6, 0.6, 0.6], seed=1)
    fake_run(tmp_path, "vdn", 5e-4, 1e-3, [0.2, 0.2, 0.2], seed=0)
    bench.main([str(tmp_path), "--per-seed"])
    lines = capsys.readouterr().out.splitlines()
    assert lines[-1] == "| vdn | 0.20, 0.60 (0.28) |"
