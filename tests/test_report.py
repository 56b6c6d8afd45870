"""code-report over a small sweep, and sweep reruns that skip finished runs."""
from __future__ import annotations

import csv
import json

import pytest

from code_torchrl.report import main as report_main
from code_torchrl.report import report
from code_torchrl.train import train
from test_train import make_cfg


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    for seed in (0, 1):
        train(make_cfg(root / f"2u1o-ave/code/seed{seed}", f"seed={seed}", "train.episodes=16", "train.eval_every=16"))
    # an unfinished run: logged episodes, no summary
    unfinished = root / "2u1o-ave/code/seed2"
    train(make_cfg(unfinished, "seed=2", "train.episodes=16", "train.eval_every=16"))
    (unfinished / "summary.json").unlink()
    return root


def test_report_writes_table_curves_and_evaluation(sweep, tmp_path):
    text = report(sweep, tmp_path, last=100, window=4)
    assert "2U1O r_ave" in text and "(n=3)" in text
    assert "unfinished" in text and "seed2" in text
    for name in ("table1.md", "table1.csv", "learning_curves.png", "learning_curves.pdf", "evaluation.md",
                 "table1_vs_paper.md", "test_metrics.md"):
        assert (tmp_path / name).is_file(), name
    rows = list(csv.DictReader(open(tmp_path / "table1.csv")))
    assert rows[0]["algo"].startswith("code[") and int(rows[0]["seeds"]) == 3


def test_evaluation_gives_cpu_time_and_peak_memory_and_counts_runs_without_them(sweep, tmp_path):
    path = sweep / "2u1o-ave/code/seed1/summary.json"
    summary = json.loads(path.read_text())
    try:
        path.write_text(json.dumps({**summary, "cpu_time_s": None}))  # resumed from a checkpoint without the count
        report(sweep, tmp_path, last=100, window=4)
    finally:
        path.write_text(json.dumps(summary))
    header, rule, row = (tmp_path / "evaluation.md").read_text().splitlines()[:3]
    cells = dict(zip(header.strip("|").split(" | "), row.strip("|").split(" | ")))
    assert rule.count("---") == len(cells) == 12
    assert cells["CPU time (s)"].endswith("(1/2)") and float(cells["CPU time (s)"].split()[0]) > 0
    assert float(cells["peak memory (MB)"].split()[0]) > 50 and "(" not in cells["peak memory (MB)"]


def test_paper_comparison_ranks_both_tables(sweep, tmp_path):
    report(sweep, tmp_path, last=100, window=4)
    rows = [line.split(" | ") for line in (tmp_path / "table1_vs_paper.md").read_text().splitlines()[2:]]
    assert len(rows) == 6 and {r[0] for r in rows} == {"| 2U1O r_ave"}  # only the setting that was run
    by_algo = {r[1]: r for r in rows}
    assert by_algo["code[dpg]"][2] == "10.35 ± 7.50" and by_algo["code[dpg]"][3] == "1"
    assert by_algo["code[dpg]"][4].endswith("(n=3)") and by_algo["code[dpg]"][6] == "1 |"
    assert by_algo["shapley"][3] == "6" and by_algo["shapley"][4] == "—"  # in the paper, not run here


def test_report_of_empty_folder_says_what_is_missing(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        report_main([str(tmp_path)])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no runs under" in err[0] and "config.yaml" in err[0]


def test_rerun_of_finished_run_is_skipped_and_overwrite_keeps_the_old_one(sweep):
    run = sweep / "2u1o-ave/code/seed0"
    before = (run / "checkpoint.pt").stat().st_mtime_ns
    summary = train(make_cfg(run, "seed=0", "train.episodes=16", "train.eval_every=16"))
    assert summary["episodes"] >= 16 and (run / "checkpoint.pt").stat().st_mtime_ns == before
    train(make_cfg(run, "seed=0", "train.episodes=8", "train.eval_every=8", "train.overwrite=true"))
    previous = [p for p in run.iterdir() if p.name.startswith("previous-")]
    assert len(previous) == 1 and (previous[0] / "checkpoint.pt").is_file()


def test_unreadable_runs_are_skipped_with_a_warning_and_the_report_comes_out(sweep, tmp_path, capsys):
    import shutil

    root = tmp_path / "runs"
    shutil.copytree(sweep / "2u1o-ave/code/seed0", root / "good")
    for name, text in (("no_algo", "env: {name: 2u1o}\nreward: ave\nseed: 0\n"), ("bad_yaml", "algo: [unclosed\n")):
        (root / name / "tensorboard").mkdir(parents=True)
        (root / name / "config.yaml").write_text(text)
    report_main([str(root), "--out", str(tmp_path / "out"), "--window", "4"])
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("code-report: warning: skipped ") for line in err)
    assert "bad_yaml: config.yaml is not valid YAML" in err[0] and "no_algo: config.yaml has no 'algo'" in err[1]
    text = (tmp_path / "out" / "report.md").read_text()
    assert "(n=1)" in text and "unreadable (left out): bad_yaml" in text


def test_report_of_a_plain_file_says_it_is_not_a_directory(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    with pytest.raises(SystemExit) as exit_info:
        report_main([str(tmp_path / "file")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is not a directory" in err[0]


def test_short_runs_still_draw_curves_with_a_legend_that_says_what_they_show(sweep, tmp_path):
    from code_torchrl.report import CURVE_LEGEND, find_runs, learning_curves

    runs = [r for r in find_runs(sweep) if r.rewards]
    assert max(len(r.rewards) for r in runs) < 100  # all shorter than the window
    drawn = learning_curves(runs, window=100, out=tmp_path)
    assert len(drawn) == 1 and drawn[0][:2] == (("2u1o", "ave"), "code[dpg] (3 seeds)")
    assert drawn[0][2] >= min(len(r.rewards) for r in runs) * 4 // 5  # a curve, not the single point of before
    assert "mean over seeds" in CURVE_LEGEND and "± 1 std across seeds" in CURVE_LEGEND


def test_one_seed_shows_its_value_and_pooled_configs_are_named(sweep, tmp_path, capsys):
    import shutil

    import yaml

    root = tmp_path / "runs"
    shutil.copytree(sweep / "2u1o-ave/code/seed1", root / "alone")  # seed0 is rerun by another test
    report(root, tmp_path / "one", last=100, window=4)
    cell = (tmp_path / "one" / "table1.md").read_text().splitlines()[2].split(" | ")[1]
    assert "±" not in cell and cell.endswith("(n=1) |")
    shutil.copytree(sweep / "2u1o-ave/code/seed2", root / "other_lr")
    cfg = yaml.safe_load((root / "other_lr" / "config.yaml").read_text())
    cfg["algo"]["actor_lr"] = 0.001
    (root / "other_lr" / "config.yaml").write_text(yaml.safe_dump(cfg))
    capsys.readouterr()
    text = report(root, tmp_path / "two", last=100, window=4)
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["code-report: warning: 2U1O r_ave code[dpg] pools 2 runs whose configs differ "
                   "in algo.actor_lr (0.0005 | 0.001)"]
    assert "pools 2 runs whose configs differ in algo.actor_lr" in text


def test_csv_logged_runs_are_reported_too(tmp_path):
    run = tmp_path / "runs" / "csv0"
    summary = train(make_cfg(run, "logger=csv", "train.episodes=16", "train.eval_every=16"))
    text = report(tmp_path / "runs", tmp_path / "out", last=100, window=4)
    assert "(n=1)" in text and f"{summary['train_last100_reward_mean']:.2f}" in text


def test_table1_and_success_tables_give_iqm_with_bootstrap_ci(sweep, tmp_path):
    pytest.importorskip("rliable.library", reason="IQM and its CI need the stats extra (rliable)")
    import numpy as np
    from rliable import library, metrics

    from code_torchrl.report import iqm_ci

    values = [1.0, 2.0, 3.0, 10.0]
    iqm, low, high = iqm_ci(values)
    assert iqm == pytest.approx(2.5) and low <= iqm <= high and iqm_ci(values) == (iqm, low, high)  # fixed seed
    np.random.seed(0)  # rliable draws from numpy's global generator (iqm_ci seeds it with its seed)
    with pytest.warns(FutureWarning):  # arch deprecates rliable's RandomState; iqm_ci silences it
        _, ci = library.get_interval_estimates({"x": np.array(values).reshape(-1, 1)},
                                               lambda x: np.array([metrics.aggregate_iqm(x)]),
                                               reps=2000, random_state=np.random.RandomState(0))
    assert (low, high) == (float(ci["x"][0, 0]), float(ci["x"][1, 0]))
    text = report(sweep, tmp_path, last=100, window=4)
    assert "<br>IQM " in text.split("## Beside")[0]  # Table 1
    assert "<br>IQM " in (tmp_path / "test_metrics.md").read_text()
    row = next(csv.DictReader(open(tmp_path / "table1.csv")))
    assert float(row["iqm_ci95_low"]) <= float(row["iqm"]) <= float(row["iqm_ci95_high"])


def test_iqm_ci_is_reproducible_whatever_numpy_global_state():
    pytest.importorskip("rliable.library", reason="IQM and its CI need the stats extra (rliable)")
    import numpy as np

    from code_torchrl.report import iqm_ci

    values = [0.81, 0.97, 0.64, 0.86, 0.74]
    results = []
    for outer in (1, 2, 3, 5, 8):
        np.random.seed(outer)
        before = np.random.get_state()[1].copy()
        results.append(iqm_ci(values))
        assert (np.random.get_state()[1] == before).all()  # the caller's generator is given back untouched
    assert len(set(results)) == 1, results
