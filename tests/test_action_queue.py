"""LeRobot 0.7's action-queue API (`drop_queued_actions`, `count_queued_actions`, read through the queues named in
`_action_queue_attrs`) on the types that serve a chunk from their own queue: after a task change `lerobot-rollout`
drops what was planned for the old instruction."""

from __future__ import annotations

import torch
from test_mvp import current, make_policy, training_batch
from test_oft import _batch, _policy


def _served_then_dropped(policy, observation) -> None:
    steps = policy.config.n_action_steps
    policy.eval()
    policy.reset()
    assert policy.count_queued_actions() == 0
    with torch.no_grad():
        policy.select_action(observation)
        assert policy.count_queued_actions() == steps - 1  # one served, the rest of the chunk queued
        policy.drop_queued_actions()
        assert policy.count_queued_actions() == 0
        policy.select_action(observation)  # a fresh chunk is planned at once
        assert policy.count_queued_actions() == steps - 1


def test_oft_drops_and_counts_its_queued_actions(metaworld_dataset):
    policy = _policy(metaworld_dataset.meta)
    assert policy.config.n_action_steps > 1
    _served_then_dropped(policy, _batch(policy, metaworld_dataset, count=1, with_action=False))


def test_swol_oft_drops_and_counts_its_queued_actions(metaworld_dataset):
    from lerobot_policy_vla_ext import SWOLOFTConfig

    policy = _policy(metaworld_dataset.meta, cls=SWOLOFTConfig, swol_target_layer=1)
    _served_then_dropped(policy, _batch(policy, metaworld_dataset, count=1, with_action=False))


def test_mvp_drops_its_queued_actions_and_keeps_its_memory():
    policy = make_policy(3)
    observation = current(training_batch(3), 3)
    _served_then_dropped(policy, observation)
    with torch.no_grad():
        pushed = policy.memory.valid.sum().item()  # frames remembered so far (two chunks planned)
        policy.drop_queued_actions()
        assert policy.memory.valid.sum().item() == pushed > 0  # the memory of past steps is not a plan: kept
