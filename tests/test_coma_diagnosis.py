"""bench/coma_diagnosis.py: a COMA checkpoint's actor and per-bin critic on its own batch."""
from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from _bench import load_bench  # noqa: E402
from _checkpoints import write_untrained_checkpoint  # noqa: E402

diag = load_bench("coma_diagnosis")

KEYS = {"episodes", "states", "collided", "eps", "n_bins", "straight_bin", "entropy", "max_entropy", "p_straight",
        "greedy_straight", "logit_spread", "q_profile", "shared", "varying", "pre_collision"}


@pytest.fixture(scope="module")
def coma_checkpoint(tmp_path_factory):
    return write_untrained_checkpoint(tmp_path_factory.mktemp("coma") / "checkpoint.pt", env="2u1o",
                                      overrides=["algo=coma"])


def test_an_untrained_coma_checkpoint_reports_its_actor_and_critic(coma_checkpoint):
    r = diag.diagnosis(str(coma_checkpoint), episodes=8, seed=5, lookback=2)
    assert set(r) == KEYS
    U = r["n_bins"]
    assert U == 11 and r["straight_bin"] == 5 and r["max_entropy"] == pytest.approx(math.log(U))
    assert r["episodes"] == 8 and r["states"] >= 8 and 0 <= r["collided"] <= 8
    assert 0.0 <= r["entropy"] <= math.log(U) + 1e-6
    assert r["entropy"] > 0.9 * math.log(U)  # an untrained actor is close to uniform
    for key in ("p_straight", "greedy_straight", "eps"):
        assert 0.0 <= r[key] <= 1.0, key
    assert r["p_straight"] == pytest.approx(1 / U, abs=0.05)
    # a fresh net's logits still vary with the state
    assert r["logit_spread"] > 0.0 and math.isfinite(r["logit_spread"])
    assert len(r["q_profile"]) == U and abs(sum(r["q_profile"])) < 1e-4  # centred on its mean over bins
    assert all(math.isfinite(v) for v in r["q_profile"])
    # shared: the mean size of each agent's profile, at least that of their average
    assert r["shared"] >= sum(abs(v) for v in r["q_profile"]) / U - 1e-6 and r["varying"] > 0.0
    pre = r["pre_collision"]
    assert [row["k"] for row in pre] == [0, 1]
    assert pre[0]["count"] == r["collided"]  # each collided episode has a last step
    assert all(math.isfinite(row["turn_minus_straight"]) for row in pre if row["count"])


def test_the_batch_is_seeded(coma_checkpoint):
    a = diag.diagnosis(str(coma_checkpoint), episodes=4, seed=7, lookback=1)
    b = diag.diagnosis(str(coma_checkpoint), episodes=4, seed=7, lookback=1)
    assert repr(a) == repr(b)  # repr: nan (no collision k steps before the end) equals itself


def test_profile_drift_trains_both_critics_under_a_uniform_actor(coma_checkpoint):
    out = diag.profile_drift(str(coma_checkpoint), episodes=4, seed=7, train_episodes=8)
    assert set(out) == {"heads", "input"}
    for row in out.values():
        assert len(row["half"]) == len(row["end"]) == 11
        assert abs(sum(row["end"])) < 1e-4
        assert row["drift"] == pytest.approx(sum(abs(e - h) for e, h in zip(row["end"], row["half"])) / 11, abs=1e-6)
        assert row["drift"] > 0.0 and row["jagged"] > 0.0  # the critic did train between the two


def test_other_algorithms_and_bad_arguments_are_one_line_errors(tmp_path, capsys):
    code = write_untrained_checkpoint(tmp_path / "code" / "checkpoint.pt", env="2u1o")
    with pytest.raises(SystemExit, match=r"^coma_diagnosis: algo 'code' is not COMA; allowed: coma$"):
        diag.main([str(code)])
    with pytest.raises(SystemExit, match="--episodes=0 and --lookback=4 must be >= 1"):
        diag.main([str(code), "--episodes", "0"])
    with pytest.raises(SystemExit, match="--profile-drift=1 is invalid; expected 0 \\(off\\) or an int >= 2"):
        diag.main([str(code), "--profile-drift", "1"])
    with pytest.raises(SystemExit, match="coma_diagnosis: "):
        diag.main([str(tmp_path / "missing.pt")])
