"""One reader per recording format: ``layouts`` (RGB-D and point-cloud folders, detection),
``rosbag`` (ROS 1/2 bags and MCAP), ``argoverse`` (Argoverse 2 scene-flow logs).
"""

__all__ = ["layouts", "rosbag", "argoverse"]
