"""The replay buffer sized in steps (``algo.buffer_steps``): whole episodes, unpadded, oldest out first."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from code_torchrl.buffer import MASK_KEY, EpisodeReplayBuffer, StepReplayBuffer, load_replay_buffer
from code_torchrl.train import Trainer
from test_algorithms import make_cfg

H = 6
KEYS = ["x", ("next", "y"), MASK_KEY]


def episodes(lengths: list[int], first_id: int = 0) -> TensorDict:
    """Collector-style padded episodes ``[k, H]``: x = episode id * 100 + step, zeros after the end."""
    k = len(lengths)
    steps = torch.arange(H)
    mask = steps < torch.tensor(lengths)[:, None]
    x = (torch.arange(first_id, first_id + k)[:, None] * 100 + steps).float() * mask
    return TensorDict({"x": x, "next": {"y": x.unsqueeze(-1) * 2}, MASK_KEY: mask, "skip": torch.ones(k, H)},
                      batch_size=[k, H])


def ids(buffer: StepReplayBuffer) -> list[int]:
    return [int(e) for e in buffer.episodes()["x"][:, 0] // 100]


def test_a_sample_is_the_episode_buffers_sample_cut_to_its_longest_episode():
    data = episodes([3, 6, 1, 4, 2])
    rows, steps = EpisodeReplayBuffer(10, H, 8, KEYS), StepReplayBuffer(40, H, 8, KEYS)
    rows.extend(data)
    steps.extend(data)
    for seed in range(5):
        torch.manual_seed(seed)
        a = rows.sample()
        torch.manual_seed(seed)
        b = steps.sample()
        T = b.shape[1]
        assert T == int(b[MASK_KEY].sum(1).max()) and bool(b[MASK_KEY][:, -1].any())
        assert set(b.keys(True, True)) == {"x", ("next", "y"), MASK_KEY}
        assert a.shape == b.shape and (a == b).all()  # both cut to the longest sampled episode


def test_only_valid_steps_take_room_and_the_oldest_episodes_leave_first():
    buffer = StepReplayBuffer(10, H, 2, KEYS)
    buffer.extend(episodes([3, 4], first_id=0))
    assert (len(buffer), buffer.steps) == (2, 7)
    buffer.extend(episodes([2], first_id=2))  # fits at 7..8
    assert ids(buffer) == [0, 1, 2]
    buffer.extend(episodes([5], first_id=3))  # does not fit before the end: starts again at 0, over 0 and 1
    assert ids(buffer) == [2, 3] and buffer.steps == 7
    buffer.extend(episodes([4], first_id=4))  # 5..8 over episode 2; 9 stays empty
    assert ids(buffer) == [3, 4]
    buffer.extend(episodes([6], first_id=5))  # wraps: the tail (episode 4) and episode 3 at 0..4 go
    assert ids(buffer) == [5]
    x = buffer.episodes()["x"][0]
    assert x.tolist() == [500.0 + t for t in range(6)]


def test_padding_is_zero_and_masked():
    buffer = StepReplayBuffer(20, H, 16, KEYS)
    buffer.extend(episodes([2, 5]))
    batch = buffer.sample()
    mask = batch[MASK_KEY]
    assert batch.shape[1] == int(mask.sum(1).max()) and (batch["x"][~mask] == 0).all()
    assert (batch["next", "y"][~mask] == 0).all()


def test_state_dict_round_trip_continues_the_same_samples():
    buffer = StepReplayBuffer(12, H, 4, KEYS)
    for first in range(0, 12, 3):
        buffer.extend(episodes([3, 5, 2], first_id=first))
    tool = load_replay_buffer(buffer.state_dict(), H, KEYS, capacity_episodes=99)  # what the benches read
    assert isinstance(tool, StepReplayBuffer) and ids(tool) == ids(buffer)
    restored = StepReplayBuffer(12, H, 4, KEYS)  # what a resumed run rebuilds
    restored.load_state_dict(buffer.state_dict())
    torch.manual_seed(0)
    a = buffer.sample()
    torch.manual_seed(0)
    assert (a == restored.sample()).all()
    more = episodes([4, 4], first_id=50)
    buffer.extend(more)
    restored.extend(more)
    assert ids(restored) == ids(buffer)


def test_a_buffer_smaller_than_one_episode_is_refused_in_one_line():
    with pytest.raises(ValueError, match=r"^algo.buffer_steps=5 is invalid; allowed: 0 \(size in episodes\) or >= "
                                         r"the horizon env.max_steps=6, so that any episode fits$"):
        StepReplayBuffer(5, H, 2, KEYS)


def test_training_with_a_step_buffer_keeps_its_episodes_across_a_resume(tmp_path):
    args = ("algo.buffer_steps=400", "train.keep_buffer=true")
    Trainer(make_cfg(tmp_path, *args, "train.episodes=8")).run()
    resumed = Trainer(make_cfg(tmp_path, *args, "train.resume=true"))
    summary = resumed.run()
    buffer = resumed.buffer
    assert isinstance(buffer, StepReplayBuffer) and len(buffer) == summary["episodes"] == 16
    assert buffer.steps == int(buffer.episodes()[MASK_KEY].sum()) <= 400
    assert summary["gradient_steps"]["critic"] == summary["updates"] > 0


def test_the_loss_does_not_depend_on_how_far_a_batch_is_padded():
    """A step buffer's batch stops at its longest episode; the episode buffer's runs to the horizon."""
    from tensordict import pad

    from code_torchrl.losses import MADDPGLoss
    from code_torchrl.models import CentralCritic, GRUActor
    from test_loss_code import OBS, S, V, make_batch

    torch.manual_seed(0)
    batch = make_batch()
    loss = MADDPGLoss(GRUActor(OBS, 3), CentralCritic(3, V * 8, S), n_agents=3, target_noise=0.0)
    short, long = loss(batch), loss(pad(batch, [0, 0, 0, 5]))
    for key in ("loss_actor", "loss_value"):
        torch.testing.assert_close(short[key], long[key])
