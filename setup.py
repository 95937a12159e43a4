from glob import glob

from setuptools import find_packages, setup

package_name = "last_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(include=[package_name, f"{package_name}.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{package_name}"]),
        (f"share/{package_name}", ["package.xml"]),
        (f"share/{package_name}/launch", glob("launch_scripts/*.launch.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="last_ros maintainers",
    maintainer_email="maintainers@last-ros.dev",
    description="LAST skill learning on BabyAI as ROS 2 nodes",
    license="MIT",
    entry_points={
        "console_scripts": [
            # nodes: `ros2 run last_ros <name>`
            "env_bridge = last_ros.nodes.env_bridge:main",
            "recorder = last_ros.nodes.recorder:main",
            "skill_node = last_ros.nodes.skill_node:main",
            "policy_node = last_ros.nodes.policy_node:main",
            "lifecycle_manager = last_ros.nodes.lifecycle_manager:main",
            # offline and orchestration tools
            "last-record = last_ros.cli.record:main",
            "last-segment = last_ros.cli.segment:main",
            "last-demo = last_ros.cli.demo:main",
            "last-train = last_ros.cli.train:main",
            "last-eval = last_ros.cli.eval:main",
            "last-experiment = last_ros.cli.experiment:main",
            "last-rl = last_ros.cli.rl:main",
        ],
    },
)
