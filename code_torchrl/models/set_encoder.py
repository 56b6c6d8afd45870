"""A swarm-size-independent actor input: the sensed objects as a set (``algo.actor_encoder=set``).

The flat actor reads the whole ``[V, 4, 2]`` observation as one vector, so its first layer
has ``V * 8`` inputs and a policy trained on one swarm cannot fly another. Here the ego row
has its own small MLP, every other row goes through one shared MLP, and a pooling over the
sensed rows that ignores their order and their number joins them; the weights do not
depend on ``n`` or ``m``.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from .features import ego_frame, way_to_target

__all__ = ["SetEncoder"]

EGO_IN = 4 * 2 + 3  # the ego row in its heading frame and the way to its target
OBJECT_IN = 4 * 2 + 1  # an object row in the ego's heading frame and its type bit (1 = UAV)


class SetEncoder(nn.Module):
    """``obs [*, V, 4, 2]`` (any ``V``) -> ``[*, 3 * width]``: ego embedding, masked mean, masked max.

    Every row is first put in the ego's heading frame (:func:`~code_torchrl.models.features.ego_frame`,
    the transform of ``EgoFrameFeatures``). Row 0 (the ego, with the way to its target) goes
    through ``Linear(11, width) + ReLU``; rows ``1 .. V-1`` through a shared
    ``Linear(9, width) + ReLU + Linear(width, width) + ReLU`` with a type bit appended, 1 for
    rows ``1 .. n_uavs - 1`` (the other UAVs) and 0 for the rest (the obstacles). Rows the UAV
    does not sense (all zero, docs/environment.md) are masked out of the mean and the max;
    with no object sensed both are zero. The embeddings are ReLU outputs (>= 0), so the max
    over the sensed rows equals the max over all rows with the unsensed ones set to zero,
    which is what is computed.

    Zero rows appended after the last row do not change the output. ``n_uavs`` only places
    the type bit; :meth:`for_uavs` gives the same weights for another swarm.
    """

    #: the actor accepts observations with any number of rows (``GRUActor`` checks only ``[4, 2]``)
    any_rows = True

    def __init__(self, n_uavs: int, width: int = 32):
        super().__init__()
        if int(n_uavs) < 1 or int(width) < 1:
            raise ValueError(f"n_uavs={n_uavs!r}, width={width!r} are invalid; expected ints >= 1")
        self.n_uavs = int(n_uavs)
        self.width = int(width)
        self.ego = nn.Sequential(nn.Linear(EGO_IN, self.width), nn.ReLU())
        self.objects = nn.Sequential(nn.Linear(OBJECT_IN, self.width), nn.ReLU(),
                                     nn.Linear(self.width, self.width), nn.ReLU())
        self.out_dim = 3 * self.width

    def for_uavs(self, n_uavs: int) -> SetEncoder:
        """This encoder (the same parameter objects) placing the type bit for a swarm of ``n_uavs``."""
        if int(n_uavs) < 1:
            raise ValueError(f"n_uavs={n_uavs!r} is invalid; expected an int >= 1")
        other = copy.copy(self)  # shares the submodules; only the plain int below differs
        other.n_uavs = int(n_uavs)
        return other

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if obs.ndim < 3 or tuple(obs.shape[-2:]) != (4, 2):
            raise ValueError(f"observation of shape {tuple(obs.shape)} does not end with [V, 4, 2]")
        # A replayed batch pads every episode to the horizon with all-zero observations (most of
        # an 8U4O batch): encode the observations that hold anything, and give the padding the
        # encoding of the zero observation, computed once.
        flat = obs.reshape(-1, *obs.shape[-3:])
        present = flat.flatten(1).ne(0).any(-1)  # [B]
        if bool(present.all()):
            return self._encode(flat).reshape(*obs.shape[:-3], self.out_dim)
        zero = self._encode(flat.new_zeros(1, *flat.shape[1:]))  # [1, out_dim]
        out = zero.expand(flat.shape[0], self.out_dim).index_put((present,), self._encode(flat[present]))
        return out.reshape(*obs.shape[:-3], self.out_dim)

    def _encode(self, obs: torch.Tensor) -> torch.Tensor:
        """``[B, V, 4, 2] -> [B, 3 * width]``; the object MLP runs on the sensed rows only."""
        rotated = ego_frame(obs)
        ego = self.ego(torch.cat([rotated[:, 0].flatten(-2), way_to_target(rotated)], -1))
        rows = rotated[:, 1:].flatten(-2)  # [B, V-1, 8]
        sensed = obs[:, 1:].flatten(-2).ne(0).any(-1)  # [B, V-1]
        index = torch.arange(1, obs.shape[-3], device=obs.device)  # [V-1]
        is_uav = (index < self.n_uavs).to(rows.dtype).expand(rows.shape[:-1]).unsqueeze(-1)
        inputs = torch.cat([rows, is_uav], -1)[sensed]  # [K, 9]
        emb = rows.new_zeros(*rows.shape[:-1], self.width).index_put((sensed,), self.objects(inputs))
        count = sensed.to(emb.dtype).sum(-1, keepdim=True)  # [B, 1]
        mean = emb.sum(-2) / count.clamp_min(1.0)
        peak = emb.amax(-2) if emb.shape[-2] > 0 else torch.zeros_like(ego)
        return torch.cat([ego, mean, peak], -1)
