#!/usr/bin/env bash
# The README's "With a ROS 2 Jazzy workspace" section, step by step: the README shows these lines and
# tests/test_ros2cli.py runs this file in a fresh workspace, so the two cannot drift.
#   REPO  what to clone: this repository's URL, or a path to a clone      WS  the workspace (default ~/ros2_ws)
# Where there is no /opt/ros/jazzy (the PyPI wheels), the caller's environment provides ROS 2.
set -eo pipefail
WS="${WS:-$HOME/ros2_ws}"
REPO="${REPO:?set REPO to this repository (its URL, or a path to a clone)}"
# --- the README's lines from here ---
mkdir -p "$WS/src" && cd "$WS/src" && git clone "$REPO" last_ros
cd "$WS" && if [ -f /opt/ros/jazzy/setup.bash ]; then source /opt/ros/jazzy/setup.bash; fi
colcon build --base-paths src/last_ros src/last_ros/msg_schemas --symlink-install
source install/setup.bash
pip install -r src/last_ros/requirements/base.txt      # in a venv with --system-site-packages

# a recorder and a bridge (two terminals; here the recorder in the background)
ros2 run last_ros recorder --ros-args -r __ns:=/w0 -p bag:=demos/w0 -p episodes:=3 &
ros2 run last_ros env_bridge --ros-args -r __ns:=/w0 -p driver:=expert -p levels:=BabyAI-GoToLocal-v0 -p episodes:=3 -p seed:=1000000
wait  # the recorder stops by itself once it has the 3 episodes
# the same pair from a launch file, in a namespace and bag of its own (demos/r<run id>)
ros2 launch last_ros record.launch.py levels:="['BabyAI-GoToLocal-v0']" episodes:=2
if ros2 bag --help > /dev/null 2>&1; then ros2 bag info demos/w0; fi   # rosbag2: a ROS 2 install, not the wheels
