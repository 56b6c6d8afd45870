"""Onboard deployment: the trained GRU actor of one UAV as TorchScript and ONNX.

A UAV runs the shared actor on its own observation, one step at a time:

    (observation [N, V, 4, 2] (or flattened [N, V·4·2]), hidden [N, H]) -> (action [N, 1], new hidden [N, H])

with ``N = 1`` onboard (any ``N`` works: a ground station can run several UAVs), ``H = 32``
and a zero hidden state at the start of an episode. The exported graph is exactly the
actor's feature map (if any: ``EgoFrameFeatures``, or the ``SetEncoder`` of
``algo.actor_encoder=set``) followed by ``GRUActorNet.step`` (encoder → one GRU step → head →
tanh), and for a run trained through the one-step safety shield (``train.shield=true``, as
``+preset=3u2o``) the shield after it: such an actor leans on the shield and flies poorly alone
(docs/results/final-configuration.md), so the shield goes where the actor goes unless
``--no-shield`` says otherwise. It holds no episode logic. ``export.json`` beside the
files says what the graph holds.

    python -m code_torchrl.export runs/3u2o-ave/code/seed0/checkpoint.pt exported/   # writes actor.pt + actor.onnx
    python -m code_torchrl.export CKPT exported/ --shield --shield-buffer 2         # the shield after any actor

Runtime use:

    session = onnx_session("exported/actor.onnx")           # onnxruntime, one intra-op thread
    action, hidden = run_onnx(session, obs, hidden)
    scripted = load_torchscript("exported/actor.pt"); action, hidden = scripted(obs, hidden)
"""
from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from code_torchrl.config import saved_config
from code_torchrl.environment import make_env
from code_torchrl.models import GRUActor, OneStepShield
from code_torchrl.trained_actor import load_actor

INPUT_NAMES = ["observation", "hidden"]
OUTPUT_NAMES = ["action", "next_hidden"]


class OnboardActor(nn.Module):
    """One UAV's actor step on plain tensors, sharing the weights of a :class:`GRUActor`: its
    feature map (if any) and :meth:`GRUActorNet.step`; with ``shield``, its action passes through
    :meth:`OneStepShield.correct` on the same observation. A set encoder's actor is exported at
    its declared swarm (``actor.for_swarm(n, m)`` first for another one)."""

    def __init__(self, actor: GRUActor, shield: OneStepShield | None = None) -> None:
        super().__init__()
        self.shield = shield
        self.obs_shape = tuple(actor.obs_shape)
        self.features = actor.features  # e.g. EgoFrameFeatures, SetEncoder, or None (flattened observation)
        self.obs_dim = int(actor.obs_dim)
        self.hidden_size = int(actor.hidden_size)
        self.net = actor.net

    def forward(self, observation: torch.Tensor, hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        obs = observation.reshape((observation.shape[0],) + self.obs_shape)
        if self.features is not None:
            x = self.features(obs)
        else:
            x = obs.reshape(observation.shape[0], self.obs_dim)
        action, h = self.net.step(x, hidden)
        if self.shield is not None:
            action = self.shield.correct(obs, action)[0]
        return action, h

    def initial_hidden(self, n: int = 1) -> torch.Tensor:
        return torch.zeros(n, self.hidden_size)


def example_inputs(actor: GRUActor, n: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.zeros(n, *actor.obs_shape), torch.zeros(n, actor.hidden_size)


def export_torchscript(actor: GRUActor, path: str | Path, shield: OneStepShield | None = None) -> Path:
    """Trace the onboard step (through ``shield`` if given) to TorchScript (``torch.jit.load(path)`` to run it)."""
    module = OnboardActor(actor, shield).eval()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TorchScript deprecation notices in recent torch
        scripted = torch.jit.trace(module, example_inputs(actor))
        scripted = torch.jit.freeze(scripted.eval())
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    scripted.save(str(path))
    return path


def export_onnx(actor: GRUActor, path: str | Path, opset: int = 17, shield: OneStepShield | None = None) -> Path:
    """Export the onboard step (through ``shield`` if given) to ONNX with a dynamic batch axis ``N``."""
    module = OnboardActor(actor, shield).eval()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    axes = {name: {0: "N"} for name in INPUT_NAMES + OUTPUT_NAMES}
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module, example_inputs(actor), str(path), input_names=INPUT_NAMES, output_names=OUTPUT_NAMES,
            dynamic_axes=axes, opset_version=opset, dynamo=False,
        )
    return path


def load_torchscript(path: str | Path) -> torch.jit.ScriptModule:
    """Load an exported TorchScript actor (silencing torch's TorchScript deprecation notice)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return torch.jit.load(str(path))


def onnx_session(path: str | Path, threads: int = 1):
    """An onnxruntime CPU session with ``threads`` intra-op threads (1 = one onboard core)."""
    import onnxruntime as ort  # the optional deploy extra: needed only to run the ONNX file

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(threads)
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


def run_onnx(session, observation, hidden) -> tuple[np.ndarray, np.ndarray]:
    """One step with an onnxruntime session; inputs as numpy float32 (or tensors)."""
    obs = observation.numpy() if isinstance(observation, torch.Tensor) else observation
    h = hidden.numpy() if isinstance(hidden, torch.Tensor) else hidden
    action, new_h = session.run(OUTPUT_NAMES, {"observation": obs.astype(np.float32, copy=False),
                                               "hidden": h.astype(np.float32, copy=False)})
    return action, new_h


def checkpoint_shield(config: dict, buffer: float | None = None, other_turns: int | None = None) -> OneStepShield:
    """The one-step shield of a run's task (its rules from a one-environment build of the saved config);
    ``buffer``: metres beyond the safety distances, ``other_turns``: turns of each sensed UAV checked
    (defaults: the run's ``train.shield_buffer`` and ``train.shield_other_turns``)."""
    cfg = saved_config(config)
    buffer = cfg.train.shield_buffer if buffer is None else buffer
    other_turns = cfg.train.shield_other_turns if other_turns is None else other_turns
    return OneStepShield.for_env(make_env(cfg, 1, 0), buffer=float(buffer), other_turns=int(other_turns)).eval()


def export_checkpoint(checkpoint: str | Path, out_dir: str | Path, shield: bool | None = None,
                      shield_buffer: float | None = None, shield_other_turns: int | None = None) -> dict[str, Path]:
    """Load a checkpoint's actor and write ``actor.pt`` (TorchScript), ``actor.onnx`` and ``export.json``.

    ``shield``: put the one-step shield after the actor (default: as the run was trained,
    ``train.shield``); ``shield_buffer``: its buffer in metres, ``shield_other_turns``: the turns of
    each sensed UAV it checks (defaults: the run's).
    """
    actor, config = load_actor(str(checkpoint))
    trained_shielded = bool(config.get("train", {}).get("shield", False))
    use_shield = trained_shielded if shield is None else bool(shield)
    for name, value in (("shield_buffer", shield_buffer), ("shield_other_turns", shield_other_turns)):
        if value is not None and not use_shield:
            raise ValueError(f"{name}={value} given without the shield; add --shield "
                             f"(this run was trained {'with' if trained_shielded else 'without'} it)")
    guard = checkpoint_shield(config, shield_buffer, shield_other_turns) if use_shield else None
    out = Path(out_dir)
    written = {"torchscript": export_torchscript(actor, out / "actor.pt", shield=guard),
               "onnx": export_onnx(actor, out / "actor.onnx", shield=guard)}
    manifest = {"checkpoint": str(checkpoint), "observation_shape": list(actor.obs_shape),
                "actor_encoder": "set" if actor.any_rows else "flat", "n_uavs": int(actor.n_agents),
                "hidden_size": int(actor.hidden_size), "shield": use_shield,
                "shield_buffer": guard.buffer if guard is not None else None,
                "shield_other_turns": guard.other_turns if guard is not None else None,
                "trained_with_shield": trained_shielded}
    written["manifest"] = out / "export.json"
    written["manifest"].write_text(json.dumps(manifest, indent=1) + "\n")
    return written


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Export a trained actor for onboard inference (TorchScript + ONNX).")
    parser.add_argument("checkpoint", help="code-train checkpoint.pt")
    parser.add_argument("out_dir", help="folder for actor.pt, actor.onnx and export.json")
    parser.add_argument("--shield", action=argparse.BooleanOptionalAction, default=None,
                        help="the one-step safety shield after the actor (default: as the run was trained)")
    parser.add_argument("--shield-buffer", type=float, default=None,
                        help="metres beyond the safety distances that the shield keeps (default: the run's)")
    parser.add_argument("--shield-other-turns", type=int, default=None,
                        help="turns of each sensed UAV that the shield checks (default: the run's)")
    args = parser.parse_args(argv)
    try:
        written = export_checkpoint(args.checkpoint, args.out_dir, args.shield, args.shield_buffer,
                                    args.shield_other_turns)
    except (FileNotFoundError, ValueError) as err:
        print(f"code-export: error: {err}", file=sys.stderr)
        sys.exit(2)
    print("exported: " + ", ".join(f"{k} {v}" for k, v in written.items()))


if __name__ == "__main__":
    main()
