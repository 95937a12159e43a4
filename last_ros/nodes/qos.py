"""The topic contract's QoS (contract.qos) as rclpy profiles: what every publisher and subscription of ours
offers and asks."""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from .. import contract


def qos_profile(topic: str) -> QoSProfile:
    q = contract.qos(topic)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST if q["history"] == "keep_last" else HistoryPolicy.KEEP_ALL,
        depth=q["depth"],
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if q["durability"] == "transient_local"
        else DurabilityPolicy.VOLATILE,
    )
