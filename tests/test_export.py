"""Onboard export: TorchScript and ONNX give the actor's actions on random observation sequences."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from code_torchrl.checkpoint import load_checkpoint, save_checkpoint
from code_torchrl.export import (
    OnboardActor,
    checkpoint_shield,
    export_checkpoint,
    export_onnx,
    export_torchscript,
    load_torchscript,
    onnx_session,
    run_onnx,
)
from code_torchrl.models import ActorSpec, GRUActor, build_actor
from code_torchrl.trained_actor import load_actor

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _checkpoints import write_untrained_checkpoint  # noqa: E402

TOL = 1e-5  # float32; measured max |difference|: 0 (TorchScript), < 1e-7 (ONNX Runtime)
B, T = 4, 25


def _observations(V: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(B, T, 1, V, 4, 2, generator=g)
    obs[:, 10:14, :, 0, 1] = 0.0  # some steps with a hovering (arrived) ego: zero velocity row
    obs[:, 14:18, :, 2:] = 0.0  # unseen objects: zero rows
    return obs


def _reference(actor: GRUActor, obs: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return actor.forward_sequence(obs)[:, :, 0]  # [B, T, 1], hidden reset at t = 0


@pytest.fixture(scope="module")
def actors(tmp_path_factory):
    torch.manual_seed(0)
    root = tmp_path_factory.mktemp("ckpt")
    trained_layout, _ = load_actor(str(write_untrained_checkpoint(root / "checkpoint.pt", "3u2o")))
    return {"checkpoint-3u2o": trained_layout, "plain-2u1o": GRUActor((3, 4, 2), 2).eval(),
            "set-3u2o": build_actor(ActorSpec((5, 4, 2), 3, encoder="set")).eval()}


@pytest.mark.parametrize("which", ["checkpoint-3u2o", "plain-2u1o", "set-3u2o"])
def test_exported_actor_matches_original(which, actors, tmp_path):
    actor = actors[which]
    obs = _observations(actor.obs_shape[0])
    ref = _reference(actor, obs)
    scripted = load_torchscript(export_torchscript(actor, tmp_path / "actor.pt"))
    session = onnx_session(export_onnx(actor, tmp_path / "actor.onnx"), threads=1)
    eager = OnboardActor(actor).eval()
    h_ts = torch.zeros(B, actor.hidden_size)
    h_eager = h_ts.clone()
    h_ort = np.zeros((B, actor.hidden_size), np.float32)
    for t in range(T):
        with torch.no_grad():
            a_ts, h_ts = scripted(obs[:, t, 0], h_ts)
            a_eager, h_eager = eager(obs[:, t, 0].flatten(1), h_eager)  # flattened input also works
        a_ort, h_ort = run_onnx(session, obs[:, t, 0].numpy(), h_ort)
        for a in (a_ts, a_eager, torch.from_numpy(a_ort)):
            assert a.shape == (B, 1)
            torch.testing.assert_close(a, ref[:, t], atol=TOL, rtol=0)
        np.testing.assert_allclose(h_ort, h_ts.numpy(), atol=TOL, rtol=0)


def test_single_uav_onnx_step_and_checkpoint_export(tmp_path):
    ckpt = write_untrained_checkpoint(tmp_path / "run" / "checkpoint.pt", "2u1o")
    written = export_checkpoint(ckpt, tmp_path / "out")
    session = onnx_session(written["onnx"])
    action, hidden = run_onnx(session, np.zeros((1, 3, 4, 2), np.float32), np.zeros((1, 32), np.float32))
    assert action.shape == (1, 1) and hidden.shape == (1, 32) and np.abs(action).max() <= 1.0
    assert load_torchscript(written["torchscript"])(torch.zeros(1, 3, 4, 2), torch.zeros(1, 32))[0].shape == (1, 1)


def _shielded_checkpoint(path: Path) -> Path:
    """An untrained 3U2O checkpoint whose run was trained through the shield (``train.shield=true``)."""
    ckpt = write_untrained_checkpoint(path, "3u2o")
    state = load_checkpoint(ckpt)
    state["config"]["train"]["shield"], state["config"]["train"]["shield_buffer"] = True, 2.0
    save_checkpoint(ckpt, state)
    return ckpt


def test_export_of_a_shield_trained_run_carries_the_shield(tmp_path):
    ckpt = _shielded_checkpoint(tmp_path / "run" / "checkpoint.pt")
    written = export_checkpoint(ckpt, tmp_path / "out")
    manifest = json.loads(written["manifest"].read_text())
    assert manifest["shield"] and manifest["trained_with_shield"] and manifest["shield_buffer"] == 2.0
    actor, config = load_actor(str(ckpt))
    shield = checkpoint_shield(config)
    obs = _observations(actor.obs_shape[0])[:, :, 0] * 0.3  # objects within a third of the sensing range
    scripted = load_torchscript(written["torchscript"])
    session = onnx_session(written["onnx"])
    eager = OnboardActor(actor).eval()
    changed = 0
    h_ts = torch.zeros(B, actor.hidden_size)
    h_ref = h_ts.clone()
    h_ort = np.zeros((B, actor.hidden_size), np.float32)
    for t in range(T):
        with torch.no_grad():
            a_ref, h_ref = eager(obs[:, t], h_ref)
            a_ref, overridden = shield.correct(obs[:, t], a_ref)
            a_ts, h_ts = scripted(obs[:, t], h_ts)
        a_ort, h_ort = run_onnx(session, obs[:, t].numpy(), h_ort)
        changed += int(overridden.sum())
        torch.testing.assert_close(a_ts, a_ref, atol=TOL, rtol=0)
        torch.testing.assert_close(torch.from_numpy(a_ort), a_ref, atol=TOL, rtol=0)
    assert 0 < changed < B * T  # the shield both kept and replaced actions on these observations


def test_export_shield_options(tmp_path):
    ckpt = _shielded_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert not json.loads(export_checkpoint(ckpt, tmp_path / "a", shield=False)["manifest"].read_text())["shield"]
    plain = write_untrained_checkpoint(tmp_path / "plain" / "checkpoint.pt", "2u1o")
    manifest = json.loads(export_checkpoint(plain, tmp_path / "b")["manifest"].read_text())
    assert not manifest["shield"] and not manifest["trained_with_shield"]
    manifest = json.loads(export_checkpoint(plain, tmp_path / "c", shield=True,
                                            shield_buffer=0.5)["manifest"].read_text())
    assert manifest["shield"] and manifest["shield_buffer"] == 0.5
    with pytest.raises(ValueError, match="shield_buffer=0.5 given without the shield"):
        export_checkpoint(plain, tmp_path / "d", shield_buffer=0.5)
    with pytest.raises(ValueError, match="shield_other_turns=5 given without the shield"):
        export_checkpoint(plain, tmp_path / "d", shield_other_turns=5)
    # the worst-turn check of the other UAVs exports as well: the traced step equals the eager one
    written = export_checkpoint(ckpt, tmp_path / "f", shield_other_turns=5)
    assert json.loads(written["manifest"].read_text())["shield_other_turns"] == 5
    actor, config = load_actor(str(ckpt))
    shield = checkpoint_shield(config, other_turns=5)
    obs = _observations(actor.obs_shape[0])[:, 0, 0] * 0.3
    h = torch.zeros(B, actor.hidden_size)
    with torch.no_grad():
        a_ref, _ = OnboardActor(actor).eval()(obs, h)
        a_ref, overridden = shield.correct(obs, a_ref)
        a_ts, _ = load_torchscript(written["torchscript"])(obs, h)
    torch.testing.assert_close(a_ts, a_ref, atol=TOL, rtol=0)
    a_ort, _ = run_onnx(onnx_session(written["onnx"]), obs.numpy(), np.zeros((B, actor.hidden_size), np.float32))
    torch.testing.assert_close(torch.from_numpy(a_ort), a_ref, atol=TOL, rtol=0)
    with pytest.raises(ValueError, match="buffer=-1.0 is invalid"):
        export_checkpoint(plain, tmp_path / "e", shield=True, shield_buffer=-1.0)
