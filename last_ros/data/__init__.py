"""Trajectories and bags (ROS-free)."""

from .bag import (BagError, BagTail, BagWriter, DamagedBagWarning, ForeignBagError, ReadStats, find_bags,
                  load_trajectories, read_trajectories)
from .trajectory import Provenance, Trajectory

__all__ = ["BagError", "BagTail", "BagWriter", "DamagedBagWarning", "ForeignBagError", "ReadStats", "find_bags",
           "load_trajectories", "read_trajectories", "Provenance", "Trajectory"]
