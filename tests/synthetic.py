"""Demonstrations without ROS: the BabyAI bot run in-process (envs.expert.demonstrate) and written to a bag
folder with the messages env_bridge publishes and the recorder stores, CDR-encoded from the bag's own
schemas. The fast tier trains and segments on these; tests/test_record_e2e.py checks that they equal a
recording through the nodes, episode for episode."""

from __future__ import annotations

from pathlib import Path

from last_ros import contract
from last_ros.data.writer import BagWriter
from last_ros.data.schemas import ros2msg_schema
from last_ros.envs.expert import demonstrate

LEVELS = ("BabyAI-GoToLocal-v0", "BabyAI-PutNextLocal-v0")
SEED = 1_000_000


def write_bag(folder: Path, levels=LEVELS, episodes: int = 3, seed: int = SEED, namespace: str = "/t",
              edit=None) -> Path:
    """`episodes` bot demonstrations of each level, seeds `seed`, `seed` + 1, ... (the bridge's, one bridge),
    as one bag in `folder`. Episode ids count across the levels, as one bridge's do. `edit(kind, msg)`: each
    message's fields as written (a bag changed in place)."""
    from mcap_ros2._dynamic import serialize_dynamic

    types = {kind: contract.TYPES[kind] for kind in (contract.OBSERVATION, contract.ACTION, contract.MISSION)}
    topics = {f"{namespace}/{kind}": name for kind, name in types.items()}
    encode = {kind: serialize_dynamic(name, ros2msg_schema(name))[name] for kind, name in types.items()}
    writer = BagWriter(folder, topics)
    clock = [1_000_000_000]

    def put(kind: str, msg: dict) -> None:
        clock[0] += 1_000  # 1 us apart: the order the nodes publish in
        msg = {"stamp": {"sec": clock[0] // 10**9, "nanosec": clock[0] % 10**9}, **msg}
        msg = edit(kind, msg) if edit else msg
        writer.write(f"{namespace}/{kind}", encode[kind](msg), clock[0])

    episode_id = 0
    for level in levels:
        for i in range(episodes):
            steps, actions, subgoals = demonstrate(level, seed + i)
            put(contract.MISSION, {"episode_id": episode_id, "run_id": "synthetic", "level": level, "seed": seed + i,
                                   "mission": steps[0].mission})
            for t, step in enumerate(steps):
                put(contract.OBSERVATION, {
                    "episode_id": episode_id, "step": step.step, "run_id": "synthetic", "level": level,
                    "seed": seed + i, "image": step.image.reshape(-1).tolist(), "direction": step.direction,
                    "last_action": actions[t - 1] if t else -1, "mission": step.mission, "reward": step.reward,
                    "terminated": step.terminated, "truncated": step.truncated})
                if t < len(actions):
                    put(contract.ACTION, {"episode_id": episode_id, "step": step.step, "run_id": "synthetic",
                                          "action": actions[t], "source": "expert", "subgoal": subgoals[t]})
            episode_id += 1
    writer.close()
    return folder
