"""Trajectories and bags (ROS-free)."""

from .bag import (BagError, BagTail, DamagedBagWarning, ForeignBagError, ReadStats, find_bags, load_trajectories,
                  read_trajectories)
from .trajectory import Provenance, Trajectory
from .writer import BagWriter

__all__ = ["BagError", "BagTail", "BagWriter", "DamagedBagWarning", "ForeignBagError", "ReadStats", "find_bags",
           "load_trajectories", "read_trajectories", "Provenance", "Trajectory"]
