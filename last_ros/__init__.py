"""last_ros: LAST (Fu et al., ICML 2024) as a ROS 2 node-based agent on BabyAI.

Everything but `last_ros.nodes` is ROS-free and works from a notebook.
"""

__version__ = "0.1.0"
