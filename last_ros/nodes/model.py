"""What the two model nodes (skill_node, policy_node) share: their checkpoint parameters, loading the
checkpoint, and reading an Observation as the models read it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import contract
from ..options import option
from ..outputs import checkpoint_problem
from .parameters import ANY, POSITIVE, ParameterError


MODEL_CONFIGURED = ("checkpoint", "device", "greedy", "window", "run_id", "wait_for_subscribers")  # read at configure


@dataclass
class ModelParameters:
    """The parameters of a node that runs a checkpoint's network (skill_node, policy_node, which word
    `checkpoint` and `greedy` for their own net)."""

    checkpoint: str = option("", "a last-train checkpoint.pt")
    device: str = option("cpu", "torch device: cpu, cuda, cuda:1, ...")
    greedy: bool = option(True, "the most likely choice; false samples it (seeded by each episode's seed)")
    window: int = option(0, "causal attention span in steps; 0: the checkpoint's", bounds=ANY)
    run_id: str = option("", "answer only this run's messages (a bridge's run_id; launch files and last-eval set "
                         "it); empty: each run from its first step 0 on")
    autostart: bool = option(True, "configure and activate at start; false: wait for a lifecycle manager")
    wait_for_subscribers: int = option(1, "take observations only once this many subscribers (the bridge or "
                                       "policy_node, a recorder) have matched the topic of its answers: what goes "
                                       "out before a subscriber matches is lost to it", bounds=POSITIVE)


def load_checkpoint_parameter(path: str, device: str, window: int = 0):
    """The `checkpoint` parameter as a last_ros.agent.Checkpoint, ready to act at once (the sentence
    encoder loaded, so the first new mission does not stall the loop); a bad one is a ParameterError."""
    if not path:  # before importing torch: a forgotten or missing checkpoint is said at once, not seconds later
        raise ParameterError("parameter checkpoint: required (a checkpoint.pt written by last-train)")
    if problem := checkpoint_problem(path):
        raise ParameterError(f"parameter checkpoint: {problem}")
    import torch

    from ..agent import Checkpoint
    from ..models.checkpoint import CheckpointError, device_problem

    if device_problem(device):
        raise ParameterError(f"parameter device={device!r}: {device_problem(device)}")
    torch.set_num_threads(1)  # one step of a small net: threads cost more than they give, beside other nodes
    try:
        ckpt = Checkpoint(path, device, window or None)
    except CheckpointError as exc:
        raise ParameterError(f"parameter checkpoint: {exc}") from None
    ckpt.goals.warm()
    return ckpt


def well_formed(msg) -> bool:
    """An Observation the models can read: a whole grid of cell values in range, a direction, a previous
    action in range. Anything else (a damaged or forged message) is ignored and counted, never a crash or a
    wrong table row in the middle of a team."""
    return (len(msg.image) == IMAGE_SIZE and 0 <= msg.direction < 4
            and -1 <= msg.last_action < contract.NUM_ACTIONS
            and bool((np.frombuffer(bytes(msg.image), np.uint8) < CELL_LIMITS).all()))


IMAGE_SIZE = int(np.prod(contract.IMAGE_SHAPE))
CELL_LIMITS = np.tile(np.array(contract.CELL_VALUES, np.uint8), IMAGE_SIZE // 3)  # flattened as the image is


def image_of(msg):
    """An Observation's grid as the (7, 7, 3) array the models read."""
    return np.asarray(msg.image, np.uint8).reshape(contract.IMAGE_SHAPE)
