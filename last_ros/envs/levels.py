"""Which BabyAI levels train and which evaluate, and which seeds each may use.

This file is the one place these lists live. The training set is every
registered BabyAI level that minigrid's BabyAIBot solves reliably, minus the
paper's five zero-shot evaluation levels and their variants (Sec. 5.1).
"""

import zlib

# Zero-shot evaluation (paper Table 1).
EVAL_LEVELS = (
    "BabyAI-BossLevel-v0",
    "BabyAI-MiniBossLevel-v0",
    "BabyAI-Synth-v0",
    "BabyAI-SynthLoc-v0",
    "BabyAI-SynthSeq-v0",
)

# Levels kept out of training, with the reason. Variants of evaluation levels
# would leak the test tasks; the rest the bot cannot demonstrate reliably
# (a sweep of 10 seeds per level, and 12 more seeds of UnlockToUnlock: 6 hung).
EXCLUDED_LEVELS = {
    "BabyAI-BossLevelNoUnlock-v0": "variant of an evaluation level",
    "BabyAI-SynthS5R2-v0": "variant of an evaluation level",
    "BabyAI-KeyInBox-v0": "bot fails at once (AssertionError)",
    "BabyAI-PutNextS5N2Carrying-v0": "bot fails at once (AssertionError)",
    "BabyAI-PutNextS6N3Carrying-v0": "bot fails at once (AssertionError)",
    "BabyAI-PutNextS7N4Carrying-v0": "bot fails at once (AssertionError)",
    "BabyAI-OpenDoorsOrderN2Debug-v0": "bot succeeds on 2 of 10 seeds",
    "BabyAI-OpenDoorsOrderN4Debug-v0": "bot succeeds on 2 of 10 seeds",
    "BabyAI-UnlockToUnlock-v0": "bot hangs on about a third to a half of seeds",
}

# The default training set: every other registered BabyAI level (82 with
# minigrid 3.2). A literal, so a minigrid upgrade cannot change it silently;
# tests/test_levels.py checks it against the registry and the lists above.
TRAIN_LEVELS = (
    "BabyAI-ActionObjDoor-v0",
    "BabyAI-BlockedUnlockPickup-v0",
    "BabyAI-FindObjS5-v0",
    "BabyAI-FindObjS6-v0",
    "BabyAI-FindObjS7-v0",
    "BabyAI-GoTo-v0",
    "BabyAI-GoToDoor-v0",
    "BabyAI-GoToImpUnlock-v0",
    "BabyAI-GoToLocal-v0",
    "BabyAI-GoToLocalS5N2-v0",
    "BabyAI-GoToLocalS6N2-v0",
    "BabyAI-GoToLocalS6N3-v0",
    "BabyAI-GoToLocalS6N4-v0",
    "BabyAI-GoToLocalS7N4-v0",
    "BabyAI-GoToLocalS7N5-v0",
    "BabyAI-GoToLocalS8N2-v0",
    "BabyAI-GoToLocalS8N3-v0",
    "BabyAI-GoToLocalS8N4-v0",
    "BabyAI-GoToLocalS8N5-v0",
    "BabyAI-GoToLocalS8N6-v0",
    "BabyAI-GoToLocalS8N7-v0",
    "BabyAI-GoToObj-v0",
    "BabyAI-GoToObjDoor-v0",
    "BabyAI-GoToObjMaze-v0",
    "BabyAI-GoToObjMazeOpen-v0",
    "BabyAI-GoToObjMazeS4-v0",
    "BabyAI-GoToObjMazeS4R2-v0",
    "BabyAI-GoToObjMazeS5-v0",
    "BabyAI-GoToObjMazeS6-v0",
    "BabyAI-GoToObjMazeS7-v0",
    "BabyAI-GoToObjS4-v0",
    "BabyAI-GoToObjS6-v1",
    "BabyAI-GoToOpen-v0",
    "BabyAI-GoToRedBall-v0",
    "BabyAI-GoToRedBallGrey-v0",
    "BabyAI-GoToRedBallNoDists-v0",
    "BabyAI-GoToRedBlueBall-v0",
    "BabyAI-GoToSeq-v0",
    "BabyAI-GoToSeqS5R2-v0",
    "BabyAI-KeyCorridor-v0",
    "BabyAI-KeyCorridorS3R1-v0",
    "BabyAI-KeyCorridorS3R2-v0",
    "BabyAI-KeyCorridorS3R3-v0",
    "BabyAI-KeyCorridorS4R3-v0",
    "BabyAI-KeyCorridorS5R3-v0",
    "BabyAI-KeyCorridorS6R3-v0",
    "BabyAI-MoveTwoAcrossS5N2-v0",
    "BabyAI-MoveTwoAcrossS8N9-v0",
    "BabyAI-OneRoomS12-v0",
    "BabyAI-OneRoomS16-v0",
    "BabyAI-OneRoomS20-v0",
    "BabyAI-OneRoomS8-v0",
    "BabyAI-Open-v0",
    "BabyAI-OpenDoor-v0",
    "BabyAI-OpenDoorColor-v0",
    "BabyAI-OpenDoorDebug-v0",
    "BabyAI-OpenDoorLoc-v0",
    "BabyAI-OpenDoorsOrderN2-v0",
    "BabyAI-OpenDoorsOrderN4-v0",
    "BabyAI-OpenRedBlueDoors-v0",
    "BabyAI-OpenRedBlueDoorsDebug-v0",
    "BabyAI-OpenRedDoor-v0",
    "BabyAI-OpenTwoDoors-v0",
    "BabyAI-Pickup-v0",
    "BabyAI-PickupAbove-v0",
    "BabyAI-PickupDist-v0",
    "BabyAI-PickupDistDebug-v0",
    "BabyAI-PickupLoc-v0",
    "BabyAI-PutNextLocal-v0",
    "BabyAI-PutNextLocalS5N3-v0",
    "BabyAI-PutNextLocalS6N4-v0",
    "BabyAI-PutNextS4N1-v0",
    "BabyAI-PutNextS5N1-v0",
    "BabyAI-PutNextS5N2-v0",
    "BabyAI-PutNextS6N3-v0",
    "BabyAI-PutNextS7N4-v0",
    "BabyAI-UnblockPickup-v0",
    "BabyAI-Unlock-v0",
    "BabyAI-UnlockLocal-v0",
    "BabyAI-UnlockLocalDist-v0",
    "BabyAI-UnlockPickup-v0",
    "BabyAI-UnlockPickupDist-v0",
)

# Seeds. Evaluation episodes use seeds below TRAIN_SEED_START; demonstrations
# use seeds from it on, so no recorded demonstration shares a seed with an
# evaluation episode of any level.
EVAL_SEED_END = 1_000_000
TRAIN_SEED_START = EVAL_SEED_END


def check_train_seed(seed: int) -> None:
    """Raise ValueError if `seed` lies in the evaluation range."""
    if seed < TRAIN_SEED_START:
        raise ValueError(
            f"seed {seed} is reserved for evaluation (seeds below {TRAIN_SEED_START}); "
            f"demonstrations use seeds >= {TRAIN_SEED_START}"
        )


# Each level draws its evaluation seeds from a block of its own: with shared seeds BossLevel and
# SynthSeq generate the same map and mission (28 of 30 seeds seen), so an average over levels would
# count one test twice. The five evaluation levels have blocks 0-4; any other level (a validation
# level, say) the block a hash of its name picks among 5-99.
EVAL_SEED_BLOCK = 10_000


def eval_seeds(level: str, n: int, first: int = 0) -> range:
    """`n` evaluation seeds of `level` from the `first`-th of its block (first + n <= EVAL_SEED_BLOCK). Every
    table starts at 0; a later range is a fresh look at a result those episodes helped choose."""
    if not (0 <= n and 0 <= first and first + n <= EVAL_SEED_BLOCK):
        raise ValueError(f"evaluation episodes {first} to {first + n} of a level: its block holds {EVAL_SEED_BLOCK}")
    blocks = EVAL_SEED_END // EVAL_SEED_BLOCK
    block = EVAL_LEVELS.index(level) if level in EVAL_LEVELS else \
        len(EVAL_LEVELS) + zlib.crc32(level.encode()) % (blocks - len(EVAL_LEVELS))
    return range(block * EVAL_SEED_BLOCK + first, block * EVAL_SEED_BLOCK + first + n)


# Online RL on a downstream task plays seeds of its own, above the demonstrations' (which stay below
# 2,000,000) and far from the evaluation range, where its progress is measured on held-out seeds.
RL_SEED_START = 2_000_000


def rl_seeds(level: str, start: int, n: int) -> range:
    """Training seeds of online RL on `level`: episodes start .. start + n of its own block."""
    block = zlib.crc32(level.encode()) % 1000
    return range(RL_SEED_START + block * 1_000_000 + start, RL_SEED_START + block * 1_000_000 + start + n)
