"""One reader per recording format (``capture.opening`` detects which one a path needs):
``open3d_folder`` (Open3D RGB-D folders), ``tum`` (TUM RGB-D), ``point_folder`` (folders of
point-cloud frames), ``realsense_bag`` (RealSense SDK ``.bag``), ``kinect_mkv`` (Azure Kinect
``.mkv``), ``rosbag`` (ROS 1/2 bags and MCAP), ``argoverse`` (Argoverse 2 scene-flow logs);
``common`` holds what several of them share (frame files, depth and colour images, intrinsics
beside the frames, the video containers' base).
"""

__all__ = ["common", "open3d_folder", "tum", "point_folder", "realsense_bag", "kinect_mkv", "rosbag", "argoverse"]
