"""Run under torchrun by tests/test_train_cli.py: every method one epoch under DDP, then LAST two epochs
whole and one epoch resumed to two, each rank a process. Not a test module itself."""

import sys
from pathlib import Path

import torch.distributed

from conftest import SMALL_MODEL
from last_ros.models import methods
from last_ros.tvi.config import TrainConfig
from last_ros.tvi.train import train


def main(bag: str, out: str) -> None:
    def cfg(name, where, epochs):
        # batch 5 of 6 episodes: the second global batch (1 episode) is smaller than the world of 2
        return TrainConfig(bags=[bag], out=str(Path(out) / where), method=name, K=8, model=SMALL_MODEL,
                           epochs=epochs, batch_size=5, val_fraction=0.0, warmup=0.5, lr=1e-3)

    quiet = dict(progress=False, log=lambda *_: None)
    torch.distributed.init_process_group("gloo")  # once: train() uses it and leaves it
    for name in sorted(methods.METHODS):
        train(cfg(name, name, 1), **quiet)
    train(cfg("last", "whole", 2), **quiet)
    train(cfg("last", "cut", 1), **quiet)
    train(cfg("last", "cut", 2), **quiet)  # resumed: each rank restores its own generator
    torch.distributed.destroy_process_group()


if __name__ == "__main__":
    main(*sys.argv[1:3])
