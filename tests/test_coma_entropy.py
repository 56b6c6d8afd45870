"""COMA with a learned entropy weight (``algo.target_entropy_weight``): the temperature of TorchRL's
discrete SAC, stepped with the actor, so a categorical policy's entropy tracks a target."""
from __future__ import annotations

import math

import pytest
import torch

from code_torchrl.algorithms import ALGORITHMS
from code_torchrl.errors import ConfigError
from code_torchrl.train import Trainer
from test_algorithms import make_cfg
from test_loss_comparisons import U, coma_batch, make


def test_without_a_target_the_weight_is_fixed_and_nothing_more_is_trained():
    loss, *_ = make("coma", entropy_coef=0.01)
    out = loss(coma_batch())
    assert loss.log_alpha is None and "loss_alpha" not in out.keys()
    assert float(out["alpha"]) == pytest.approx(0.01)


@pytest.mark.parametrize("weight, sign", [(1.0, 1.0), (0.01, -1.0)])
def test_the_weight_rises_below_the_target_entropy_and_falls_above_it(weight, sign):
    """An entropy is at most log U: a target of log U is above it, so descending ``loss_alpha``
    raises alpha; an untrained policy is near uniform, above a target near 0, so alpha's gradient
    points down (the projection then holds it at its start)."""
    loss, *_ = make("coma", entropy_coef=0.1, target_entropy_weight=weight)
    out = loss(coma_batch())
    entropy = float(out["policy_entropy"])
    assert float(out["loss_alpha"].detach()) == pytest.approx(math.log(0.1) * (entropy - weight * math.log(U)),
                                                              abs=1e-5)
    out["loss_alpha"].backward()
    step = -float(loss.log_alpha.grad)  # the direction gradient descent moves log(alpha)
    assert math.copysign(1.0, step) == sign
    assert float(out["alpha"]) == pytest.approx(0.1)


def test_the_bonus_is_on_the_actors_own_policy_not_the_eps_mixed_one():
    """Mixing with the uniform policy raises the entropy (it is concave): with eps = 0.2 in the
    batch the policy's own entropy is below the mixed one's, and the bonus follows the former."""
    loss, *_ = make("coma", entropy_coef=0.5)
    bare, *_ = make("coma")
    torch.manual_seed(0)
    out = loss(coma_batch())
    torch.manual_seed(0)
    ref = bare(coma_batch())
    assert float(out["policy_entropy"]) < float(out["entropy"])
    torch.testing.assert_close(out["loss_actor"], ref["loss_actor"] - 0.5 * out["policy_entropy"])


def test_alpha_never_falls_below_its_start():
    loss, *_ = make("coma", entropy_coef=0.1, target_entropy_weight=0.5)
    with torch.no_grad():
        loss.log_alpha.fill_(math.log(1e-4))  # e.g. after steps down that the projection undoes
    out = loss(coma_batch())
    assert float(out["alpha"]) == pytest.approx(0.1) and float(loss.log_alpha) == pytest.approx(math.log(0.1))


def test_the_actor_loss_carries_the_entropy_bonus_at_the_current_weight():
    fixed, *_ = make("coma", entropy_coef=0.3)
    learned, *_ = make("coma", entropy_coef=0.3, target_entropy_weight=0.5)
    torch.manual_seed(0)
    a = fixed(coma_batch())
    torch.manual_seed(0)
    b = learned(coma_batch())
    torch.testing.assert_close(a["loss_actor"], b["loss_actor"])
    # the actor's term does not train alpha: only loss_alpha does
    b["loss_actor"].backward()
    assert learned.log_alpha.grad is None


@pytest.mark.parametrize("kw, message", [
    ({"entropy_coef": 0.1, "target_entropy_weight": 0.0},
     "target_entropy_weight=0.0 is invalid; allowed: None or a float in (0, 1]"),
    ({"entropy_coef": 0.0, "target_entropy_weight": 0.5}, "entropy_coef=0.0 is invalid with a target entropy"),
])
def test_the_loss_refuses_bad_settings(kw, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[")):
        make("coma", **kw)


@pytest.mark.parametrize("kw, message", [
    ({"target_entropy_weight": 1.5, "entropy_coef": 0.1},
     r"algo.target_entropy_weight=1.5 is invalid; allowed: null or a float in \(0, 1\]"),
    ({"target_entropy_weight": 0.5},
     r"algo.entropy_coef=0.0 is invalid; allowed: a float > 0 with algo.target_entropy_weight set"),
    ({"target_entropy_weight": 0.5, "entropy_coef": 0.1, "alpha_lr": 0.0},
     r"algo.alpha_lr=0.0 is invalid; allowed: > 0"),
])
def test_the_config_refuses_bad_settings_in_one_line(kw, message):
    with pytest.raises(ConfigError, match=rf"^{message}"):
        ALGORITHMS["coma"](**kw).check()


def test_alpha_steps_with_the_actor_on_its_own_optimiser_and_resumes(tmp_path):
    overrides = ["algo=coma", "algo.target_entropy_weight=0.5", "algo.entropy_coef=0.05", "algo.alpha_lr=0.02"]
    trainer = Trainer(make_cfg(tmp_path, *overrides, "train.episodes=8"))
    first = trainer.run()
    opt = trainer.learner.optimizers["alpha"]
    assert opt.param_groups[0]["lr"] == 0.02
    assert {int(s["step"]) for s in opt.state.values()} == {first["gradient_steps"]["actor"]}
    assert float(trainer.learner.loss.alpha) >= 0.05  # never below its start
    resumed = Trainer(make_cfg(tmp_path, *overrides, "train.resume=true"))
    second = resumed.run()
    steps = {int(s["step"]) for s in resumed.learner.optimizers["alpha"].state.values()}
    assert (steps == {second["gradient_steps"]["actor"]}
            and second["gradient_steps"]["actor"] > first["gradient_steps"]["actor"])
