"""The topic contract as plain data: names, message types and QoS.

ROS-free so that the bag writer (which stamps the offered QoS into the bag)
and the nodes (which turn it into rclpy profiles) share one definition.
Topic names are relative, so namespaces and remapping work.
"""

OBSERVATION = "observation"
ACTION = "action"
SKILL = "skill"
TERMINATION = "termination"
MISSION = "mission"
# env_bridge's rendered frame of each step, with render:=true: for viewers (rqt_image_view, RViz, Foxglove),
# stamped as its observation. Bags record it when it is published; videos never need it (last-video replays).
IMAGE = "image"

# What the messages carry (msg_schemas/msg): Observation.image is the agent's VIEW x VIEW partial view,
# (object, colour, state) indices per cell, flattened; Action.action is one of minigrid's action ids,
# in its order.
VIEW = 7
IMAGE_SHAPE = (VIEW, VIEW, 3)
# Each cell's (object, colour, state) index is below these (minigrid's OBJECT_TO_IDX, COLOR_TO_IDX,
# STATE_TO_IDX); the models read one row of a table per value, so a larger one is a damaged message.
CELL_VALUES = (11, 6, 3)
ACTION_NAMES = ("left", "right", "forward", "pickup", "drop", "toggle", "done")
NUM_ACTIONS = len(ACTION_NAMES)
# No episode is longer (env_bridge refuses a max_steps past it; the longest BabyAI limit is a few
# thousand): a message of a later step is damaged or forged, and refused before anything counts to it.
MAX_STEP = 2**20
# Action.source of a policy node's answer "I cannot play this episode": it keeps to the observation's run
# but did not see the episode begin (restarted in its middle), and pi needs the episode from step 0.
# The bridge ends the episode there, truncated, instead of waiting out its action timeout.
CANNOT_JOIN = "cannot join"

TYPES = {
    OBSERVATION: "last_ros_msgs/msg/Observation",
    ACTION: "last_ros_msgs/msg/Action",
    SKILL: "last_ros_msgs/msg/Skill",
    TERMINATION: "last_ros_msgs/msg/Termination",
    MISSION: "last_ros_msgs/msg/Mission",
    IMAGE: "sensor_msgs/msg/Image",
}

# The lockstep loop is reliable and keeps all: a recorder that falls behind a
# fast expert loses nothing (the publisher holds samples until acknowledged).
_INFINITE = {"sec": 9223372036, "nsec": 854775807}  # RMW_DURATION_INFINITE


def qos(topic: str) -> dict:
    """The QoS every publisher of `topic` offers, in rosbag2's metadata (v9) form.

    The mission is latched for late joiners, and keeps all: with a depth of 1 a mission published
    before the last one was acknowledged replaced it, and a fast run lost most of them (22 of 30)."""
    latched = topic == MISSION
    # A frame is a view, not data: the newest few, so that a slow viewer never holds the bridge back.
    frames = topic == IMAGE
    return {
        "history": "keep_last" if frames else "keep_all",
        "depth": 4 if frames else 0,
        "reliability": "reliable",
        "durability": "transient_local" if latched else "volatile",
        "deadline": dict(_INFINITE),
        "lifespan": dict(_INFINITE),
        "liveliness": "automatic",
        "liveliness_lease_duration": dict(_INFINITE),
        "avoid_ros_namespace_conventions": False,
    }
