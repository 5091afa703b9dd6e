"""Calibration: boards, board studio, Zhang intrinsics, rig bundle adjustment."""
