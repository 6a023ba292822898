"""Camera calibration for a real rig: boards, detection, intrinsics, relative pose and placement.

Pure functions over images and arrays (no files, no clock): the ``rig calibrate`` commands
(:mod:`services.cli.calibrate`) read the photos and write the rig file.
"""

from vision.calibration.boards import Board, board_image, load_board, parse_board_spec
from vision.calibration.detect import Detection, detect_board
from vision.calibration.extrinsics import (
    PlaceResult,
    RelativeResult,
    chain_pose,
    place_camera,
    relative_pose,
    rotation_angle_deg,
)
from vision.calibration.intrinsics import (
    IntrinsicsResult,
    IntrinsicsSettings,
    calibrate_intrinsics,
    corners_image,
    coverage_image,
)
from vision.calibration.realism import PhotoSettings, realistic_photo

__all__ = [
    "Board",
    "Detection",
    "IntrinsicsResult",
    "IntrinsicsSettings",
    "PhotoSettings",
    "PlaceResult",
    "RelativeResult",
    "board_image",
    "calibrate_intrinsics",
    "chain_pose",
    "corners_image",
    "coverage_image",
    "detect_board",
    "load_board",
    "parse_board_spec",
    "place_camera",
    "realistic_photo",
    "relative_pose",
    "rotation_angle_deg",
]
