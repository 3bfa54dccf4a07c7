"""Export an MCAP file to another recording format. `ros2`: a rosbag2 folder (one MCAP file with ros2msg
schemas and CDR messages, and metadata.yaml) that `ros2 bag play`, `ros2 bag info`, rosbags and the MCAP
tools read: point clouds as sensor_msgs/PointCloud2, images as Image or CompressedImage, camera
calibration as CameraInfo, fixes as NavSatFix, /tf_static as one tf2_msgs/TFMessage (transient-local QoS),
ground truth as nav_msgs/Odometry, estimates as geometry_msgs/PoseWithCovarianceStamped, the project's
other JSON messages as std_msgs/String. Times are unchanged. Nothing is left at OUT on an error."""

from __future__ import annotations

import argparse
from pathlib import Path

from unloc_stream.cli.arguments import add_quiet_argument

EXAMPLES = """examples:
  unloc export ros2 drive.mcap -o drive_ros2/
  unloc export ros2 scored.mcap -o scored_ros2/ --force     (replace an earlier export)
  ros2 bag play drive_ros2/                                   (then, with ROS 2)
  rosbags-convert --src drive_ros2 --dst drive.bag            (a ROS 1 bag of it)
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `unloc export`."""
    parser.add_argument(
        "format", choices=("ros2",), help="what to write: ros2 (a rosbag2 folder, MCAP storage)"
    )
    parser.add_argument("file", help="the MCAP file to export")
    parser.add_argument("-o", "--output", required=True, metavar="OUT", help="the bag folder to create")
    parser.add_argument(
        "--force", action="store_true", help="replace OUT when it is a rosbag2 folder already"
    )
    add_quiet_argument(parser, also="no summary on stdout")


def run(args: argparse.Namespace) -> int:
    """Export, then print what the bag holds."""
    from unloc_stream.batch.ros2_export import export_ros2, print_summary

    out = Path(args.output)
    stats = export_ros2(Path(args.file), out, force=args.force, progress=not args.quiet)
    if not args.quiet:
        print_summary(stats, out)
    return 0
